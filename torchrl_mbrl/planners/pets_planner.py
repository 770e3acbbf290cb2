"""PETS's planner: CEM/iCEM over action sequences scored by particles through the ensemble."""

from __future__ import annotations

import contextlib
import dataclasses
import math
import time
import warnings
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp
from torchrl.modules.planners import MPCPlannerBase

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.models.dynamics import PROPAGATIONS
from torchrl_mbrl.planners.config import PlannerConfig
from torchrl_mbrl.planners.objectives import ParticleObjective, sanitize_scores
from torchrl_mbrl.planners.optimizers import CEMOptimizer, ICEMOptimizer, OptimResult

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = ["ON_NONFINITE", "PROPAGATIONS", "PETSPlanner", "PlanEvaluation"]

#: What :class:`PETSPlanner` does when every candidate's score is non-finite.
ON_NONFINITE = ("raise", "previous_plan")

_CFG = PlannerConfig()  # the keyword defaults below (the PETS paper's setting) live there


@dataclasses.dataclass
class PlanEvaluation:
    """The chosen plan rolled out by the planner's particles (:meth:`PETSPlanner.evaluate_plan`).

    Attributes:
        actions (Tensor): `[B, H, A]` the plan in the env's units (``actions[:, 0]`` is the
            action the planner emitted).
        states (Tensor): `[B, P, H + 1, o]` particle states; ``states[:, :, 0]`` is the start.
        rewards (Tensor): `[B, P, H]` float32 task rewards along each particle (0 after its
            first done step; NaN where the model produced a non-finite state).
        done (Tensor): bool `[B, P, H]`, whether the particle is done after step ``t``.
        members (Tensor): long `[P]` each particle's starting member (TS∞: its member).
    """

    actions: torch.Tensor
    states: torch.Tensor
    rewards: torch.Tensor
    done: torch.Tensor
    members: torch.Tensor

    @property
    def first_reward(self) -> torch.Tensor:
        """`[B]` the particles' mean predicted reward of the first (executed) action, over
        the particles whose first step is finite (NaN if none is)."""
        return self.rewards[:, :, 0].nanmean(dim=1)

    @property
    def predicted_return(self) -> torch.Tensor:
        """`[B]` the plan's particle-mean return over the horizon (non-finite particles
        left out)."""
        return self.rewards.sum(-1).nanmean(dim=1)


class PETSPlanner(MPCPlannerBase):
    """Model-predictive control with probabilistic ensembles and trajectory sampling (PETS).

    At each call the planner searches action sequences ``[H, A]`` with the cross-entropy
    method (or iCEM) and returns the first action of the result. Each candidate sequence is
    scored from its own ``num_particles`` state particles started at the observed state and
    propagated through the learned ensemble: candidates, particles and ensemble members are
    three different things. With ``propagation="tsinf"`` each particle keeps one elite
    member for the whole horizon (members are spread evenly over a candidate's particles,
    the same split for every candidate); with ``"ts1"`` the model draws a fresh member for
    every particle at every step; ``"expectation"`` propagates the ensemble's mean (no
    sampling). All ``num_candidates x num_particles`` particles advance in one batched model
    call per time step. A particle stops accruing reward after its first ``done`` step (that
    step's reward still counts).

    Two paths, one result: over a bare :class:`~torchrl_mbrl.envs.ModelEnv` (or an env with
    the same ``step_tensors``/``elite_ids`` interface) the rollouts call
    :meth:`ModelEnv.step_tensors` directly, without tensordicts (the fast path). Over a
    ``TransformedEnv`` with any transform stacked on the model env (a reward transform,
    ``StepCounter``, ...), or over any other TorchRL env, they go through ``env.reset`` and
    ``env.step`` (no auto-resets: a particle's return stops at its first done step), so every
    transform is honoured; the particles are then rows of a ``[*batch, candidates *
    particles]`` tensordict and, for a ``ModelEnv`` underneath, their members are set
    through its ``"member"`` state. A model env with a ``batch_size`` (any observation batch
    is flattened into the particle rows) is planned on the fast path; the tensordict path
    needs ``batch_size=()``, since TorchRL steps a batch-sized env only with tensordicts of
    exactly that batch size.

    The candidate score is the ``objective`` over particle returns; ``"mean"`` is PETS
    (risk-neutral). ``"mean_std"``, ``"cvar"``, ``"worst"`` and ``epistemic_coef`` are
    explicit risk/exploration choices (see :class:`~torchrl_mbrl.planners.ParticleObjective`).
    ``disagreement_coef > 0`` is another explicit choice, not part of PETS: each candidate
    also propagates one deterministic *nominal* trajectory (the elites' mean prediction,
    every elite on every row: ``E_elite x N`` extra rows per step, ``num_candidates`` rather
    than ``num_candidates x num_particles``), and its score loses ``disagreement_coef`` times
    the sum over the horizon of the elites' next-state disagreement along it
    (:meth:`DynamicsModel.elite_mean_step`, normalised units): a preference for plans that
    stay where the model has data. (Measured on InvertedPendulum-v5, whose rail failures are
    a planning problem, it did not help: ``examples/benchmarks/results/pets_returns.md``.)
    Non-finite returns rank last; the emitted action is always finite and inside the bounds.
    When *every* candidate of a batch row scores non-finite (e.g. a model with NaN weights),
    the planner raises :class:`~torchrl_mbrl._common.nonfinite.NonFiniteError`, or, with
    ``on_nonfinite="previous_plan"``, warns and executes the previous plan shifted one step
    (the centre of the bounds if there is none).

    Warm start: the solution of the previous call, shifted one step (last step reset to the
    centre of the bounds), is the next call's initial mean; the std restarts at
    ``init_std``. The warm start is dropped (the planner starts from the centre) when

    - :meth:`reset` is called (do this at every episode start when driving the planner
      yourself; :class:`~torchrl_mbrl.pets.PETS` does),
    - the input tensordict carries ``"is_init"`` (torchrl's ``InitTracker`` transform) or
      ``"step_count"`` (``StepCounter``) marking a first step, row by row,
    - the batch size of the input changes.

    Without any of these (e.g. a bare ``GymWrapper`` rollout), episode ``k+1`` starts from
    episode ``k``'s last plan shifted once; the std reset keeps the search wide, so that
    costs little, but add ``InitTracker()`` to be exact.

    Args:
        model_env (EnvBase): a :class:`~torchrl_mbrl.envs.ModelEnv`, a ``TransformedEnv``
            over one, or any TorchRL env with a bounded ``action_spec`` whose ``reset(td)``
            takes the start state under ``model_observation_key``. The fast path needs
            ``step_tensors(obs, action, member, done, *, propagation, dtype)`` and
            ``elite_ids`` (as :class:`~torchrl_mbrl.envs.ModelEnv` has them).
        planning_horizon (int): ``H``. Every default is the PETS paper's setting, declared
            once in :class:`~torchrl_mbrl.planners.PlannerConfig`
            (``PETSPlanner(model_env, **PlannerConfig().planner_kwargs())`` is the default
            planner).
        optim_steps (int): CEM iterations per action.
        num_candidates (int): action sequences per iteration (iCEM: of the first iteration).
        top_k (int): top candidates per iteration (CEM's "elites": the candidates the
            proposal is refitted to; not the ensemble's elite members).
        num_particles (int): particles per candidate.
        propagation (str): ``"tsinf"`` (TS∞), ``"ts1"`` or ``"expectation"``.
        objective (str): ``"mean"`` (PETS), ``"mean_std"``, ``"cvar"`` or ``"worst"``.
        alpha (float): CEM momentum (weight of the previous proposal; the PETS smoothing).

    Keyword Args:
        optimizer (str): ``"cem"`` or ``"icem"``.
        risk_coef (float): lambda in ``mean - lambda * std`` (``objective="mean_std"``).
        cvar_level (float): tail fraction for ``objective="cvar"``.
        epistemic_coef (float): coefficient of the ensemble-disagreement term (std across
            members of member-wise mean returns; needs ``"tsinf"``): ``< 0`` penalty,
            ``> 0`` bonus, ``0`` (default) none.
        disagreement_coef (float): weight (``>= 0``) of the nominal trajectory's summed
            next-state disagreement subtracted from each candidate's score; 0 (default)
            disables it and its extra model rows.
        init_std (float): initial proposal std in units of half the action range.
        min_std (float): floor of the proposal std (same units).
        return_mode (str, optional): ``"mean"`` or ``"best"``; default ``"mean"`` for CEM
            (the smoothed mean, as in PETS) and ``"best"`` for iCEM.
        beta (float): iCEM colored-noise exponent.
        population_decay (float): iCEM population decay factor.
        keep_top_fraction (float): iCEM's carry-over fraction of top candidates
            (``keep_elites_fraction`` is its deprecated name).
        warm_start (bool): shift the previous solution into the next call.
        autocast_dtype (torch.dtype, optional): compute dtype of the ensemble matmuls (e.g.
            ``torch.bfloat16`` on CPUs with bf16 matmul units), passed to
            ``step_tensors(..., dtype=)`` on the fast path (the task's reward stays float32);
            on the tensordict path the rollout runs under ``torch.autocast``. Returns are
            accumulated in float32.
        on_nonfinite (str): ``"raise"`` (default) or ``"previous_plan"``, see above.
        terminal_value (callable or TensorDictModule, optional): **an extension, not part of
            PETS**: a value estimate ``V`` of the state at the end of the horizon, mapping the
            model env's observations `[*, o]` to values `[*]` (or `[*, 1]`); a
            ``TensorDictModule`` reads its first ``in_key`` and writes its first
            ``out_key``. Each particle's return becomes ``sum_t discount**t r_t +
            discount**H V(s_H)`` before the objective aggregates the particles (so
            ``"mean"``, ``"cvar"`` and ``"worst"`` all see it); a particle that terminated
            inside the horizon gets no terminal value. ``None`` (default) is PETS's own score.
            E.g. :class:`sb3_mbrl.SACStateValue` turns a trained SAC / MBPO critic into one.
        discount (float): ``gamma`` in ``(0, 1]`` of the sum above (default 1: PETS's
            undiscounted return; use the value's own discount, e.g. SAC's ``gamma``, with a
            terminal value).
        seed (int, optional): seed of the planner's sampling generator.
        observation_key (NestedKey): where the real env's observation is read.
        model_observation_key (NestedKey): the model env's observation/state key (default
            ``"observation"``); its spec gives the observation size and dtype.
        action_key (NestedKey): where the action is written.

    Attributes:
        last_info (dict): about the last call: ``plan_time_s``, ``num_evaluated``
            (candidates scored per batch row), ``model_rows`` (rows pushed through the
            model: particle-steps, plus ``E_elite`` per nominal step), ``best_score``,
            ``top_score_mean``, ``proposal_std``, ``path`` (``"step_tensors"`` or
            ``"rollout"``) and ``fallback_rows`` (rows that fell back to the previous plan);
            with a ``terminal_value``, also ``terminal_value`` (the mean discounted terminal
            value of the last iteration's particles, 0 for terminated ones) and
            ``terminal_share`` (its share of the particles' mean absolute score:
            ``mean|gamma^H V| / (mean|sum_t gamma^t r_t| + mean|gamma^H V|)``).
        total_model_rows (int): model rows (as in ``model_rows``) since construction (a
            model-call budget).

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl_mbrl.envs import ModelEnv, get_task
        >>> from torchrl_mbrl.models import DynamicsModel
        >>> task = get_task("Pendulum-v1")
        >>> model = DynamicsModel(3, 1, task=task, num_members=3, num_elites=2,
        ...                       hidden_sizes=(16,), seed=0)
        >>> model_env = ModelEnv(model, task, action_low=-2.0, action_high=2.0, seed=0)
        >>> planner = PETSPlanner(model_env, planning_horizon=5, optim_steps=2,
        ...                       num_candidates=20, top_k=4, num_particles=4, seed=0)
        >>> td = planner(TensorDict({"observation": torch.zeros(3)}, []))
        >>> td["action"].shape, bool(td["action"].abs() <= 2.0)
        (torch.Size([1]), True)
        >>> planner.last_info["model_rows"]  # 20 candidates x 4 particles x 5 steps x 2 iters
        800

        As the policy of a real env (``GymWrapper(make_env("Pendulum-v1")).rollout(200,
        planner)``) or of a torchrl ``Collector``, the planner reads ``"observation"`` and
        writes ``"action"``. A transform on the model env is planned through:

        >>> from torchrl.envs import StepCounter, TransformedEnv
        >>> counted = TransformedEnv(model_env, StepCounter())
        >>> planner = PETSPlanner(counted, planning_horizon=5, optim_steps=2,
        ...                       num_candidates=20, top_k=4, num_particles=4, seed=0)
        >>> _ = planner(TensorDict({"observation": torch.zeros(3)}, []))
        >>> planner.last_info["path"]
        'rollout'
    """

    def __init__(
        self,
        model_env: EnvBase,
        planning_horizon: int = _CFG.planning_horizon,
        optim_steps: int = _CFG.optim_steps,
        num_candidates: int = _CFG.num_candidates,
        top_k: int = _CFG.top_k,
        num_particles: int = _CFG.num_particles,
        propagation: str = _CFG.propagation,
        objective: str = _CFG.objective,
        alpha: float = _CFG.alpha,
        *,
        optimizer: str = _CFG.optimizer,
        risk_coef: float = _CFG.risk_coef,
        cvar_level: float = _CFG.cvar_level,
        epistemic_coef: float = _CFG.epistemic_coef,
        disagreement_coef: float = _CFG.disagreement_coef,
        init_std: float = _CFG.init_std,
        min_std: float = _CFG.min_std,
        return_mode: str | None = _CFG.return_mode,
        beta: float = _CFG.beta,
        population_decay: float = _CFG.population_decay,
        keep_top_fraction: float = _CFG.keep_top_fraction,
        warm_start: bool = _CFG.warm_start,
        autocast_dtype: torch.dtype | None = None,
        on_nonfinite: str = _CFG.planner_on_nonfinite,
        terminal_value: Callable[[torch.Tensor], torch.Tensor] | TensorDictModuleBase | None = None,
        discount: float = 1.0,
        seed: int | None = None,
        observation_key: Any = "observation",
        model_observation_key: Any = "observation",
        action_key: Any = "action",
        keep_elites_fraction: float | None = None,
    ) -> None:
        super().__init__(env=model_env, action_key=action_key)
        # The planner reads only the real observation (ModelEnv's "member" is model state).
        self.in_keys = [observation_key]
        self.observation_key = observation_key
        self.model_observation_key = model_observation_key
        if keep_elites_fraction is not None:
            warnings.warn(
                "keep_elites_fraction is deprecated; use keep_top_fraction (CEM's top "
                "candidates, not the ensemble's elite members).",
                DeprecationWarning,
                stacklevel=2,
            )
            keep_top_fraction = keep_elites_fraction
        spec = model_env.action_spec
        if not isinstance(spec, Bounded):
            raise ValueError(
                "PETSPlanner needs bounded actions (a torchrl Bounded action_spec); got "
                f"{type(spec).__name__}. Build the ModelEnv with action_low/action_high."
            )
        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}.")
        if num_particles < 1:
            raise ValueError(f"num_particles must be >= 1, got {num_particles}.")
        if optimizer not in ("cem", "icem"):
            raise ValueError(f"optimizer must be 'cem' or 'icem', got {optimizer!r}.")
        if on_nonfinite not in ON_NONFINITE:
            raise ValueError(f"on_nonfinite must be one of {ON_NONFINITE}, got {on_nonfinite!r}.")
        # The fast path calls step_tensors of the env itself, never of an env under transforms.
        self._base_env, stacked = _unwrap(model_env)
        self._fast = not stacked and hasattr(self._base_env, "step_tensors")
        self.objective = ParticleObjective(
            objective, risk_coef=risk_coef, cvar_level=cvar_level, epistemic_coef=epistemic_coef
        )
        if self.objective.needs_members and propagation != "tsinf":
            raise ValueError(
                "epistemic_coef != 0 compares the returns of particles that keep different "
                "ensemble members; it needs propagation='tsinf'."
            )
        if not (math.isfinite(disagreement_coef) and disagreement_coef >= 0.0):
            raise ValueError(f"disagreement_coef must be finite and >= 0, got {disagreement_coef}.")
        if disagreement_coef > 0.0 and not (self._fast and hasattr(model_env, "nominal_step")):
            raise ValueError(
                "disagreement_coef > 0 needs model_env.nominal_step(obs, action, done) on a "
                "bare torchrl_mbrl.envs.ModelEnv (no transforms stacked on it)."
            )
        self._has_members = hasattr(self._base_env, "elite_ids") and (
            self._fast or "member" in self._base_env.state_spec.keys()
        )
        if self._fast and not hasattr(self._base_env, "elite_ids"):
            raise ValueError(
                "model_env.step_tensors needs an elite_ids attribute (the ensemble members that "
                "propagate particles); torchrl_mbrl.envs.ModelEnv provides it."
            )
        if self.objective.needs_members and not self._has_members:
            raise ValueError(
                "epistemic_coef != 0 needs particles with ensemble members (a ModelEnv)."
            )
        if not self._fast and tuple(model_env.batch_size) != ():
            raise ValueError(
                f"planning through {type(model_env).__name__} adds candidates x particles as "
                f"a batch dim, but the env has batch_size={tuple(model_env.batch_size)} (TorchRL "
                "steps such an env only with tensordicts of exactly that batch size); build "
                "the ModelEnv with batch_size=() (any observation batch still works)."
            )
        env_propagation = getattr(self._base_env, "propagation", None)
        if not self._fast and env_propagation not in (None, propagation):
            raise ValueError(
                f"planning through {type(model_env).__name__} steps the ModelEnv with its own "
                f"propagation={env_propagation!r}, but the planner was given "
                f"propagation={propagation!r}; build the ModelEnv with "
                f"propagation={propagation!r} (or plan on the bare ModelEnv)."
            )
        if not (math.isfinite(discount) and 0.0 < discount <= 1.0):
            raise ValueError(f"discount must be in (0, 1], got {discount}.")
        if terminal_value is not None and not callable(terminal_value):
            raise TypeError(
                "terminal_value must be a callable [*, o] -> [*] or a TensorDictModule, got "
                f"{type(terminal_value).__name__}."
            )
        self.terminal_value = terminal_value
        self.discount = float(discount)
        self._terminal_stats: list[torch.Tensor] = []
        self.disagreement_coef = float(disagreement_coef)
        self.planning_horizon = int(planning_horizon)
        self.optim_steps = int(optim_steps)
        self.num_candidates = int(num_candidates)
        self.top_k = int(top_k)
        self.num_particles = int(num_particles)
        self.propagation = propagation
        self.alpha = float(alpha)
        self.optimizer_name = optimizer
        self.warm_start = bool(warm_start)
        self.autocast_dtype = autocast_dtype
        self.on_nonfinite = on_nonfinite
        self.seed = seed
        self._device = torch.device(model_env.device) if model_env.device is not None else None
        self.generator = torch.Generator(device=self._device or "cpu")
        self.generator.manual_seed(int(seed) if seed is not None else torch.seed() % 2**63)
        # Bounds of one env row: a batch-sized model env repeats them over its batch dims.
        self.action_dim = int(spec.shape[-1])
        low = spec.space.low.expand(spec.shape).reshape(-1, self.action_dim)
        high = spec.space.high.expand(spec.shape).reshape(-1, self.action_dim)
        if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
            raise ValueError(
                "PETSPlanner needs the same action bounds on every row of the model env's batch."
            )
        low, high = low[0], high[0]
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"action bounds must be finite with high > low, got {low}, {high}.")
        self.action_dtype = spec.dtype
        # MPCPlannerBase projects the output with action_spec: the per-row spec, so that any
        # input batch shape (not only the model env's batch_size) gets its own action.
        self.action_spec = Bounded(low, high, (self.action_dim,), device=spec.device,
                                   dtype=spec.dtype)
        obs_spec = model_env.observation_spec.get(model_observation_key, None)
        if obs_spec is None:
            raise ValueError(
                f"the model env has no observation {model_observation_key!r} (its keys: "
                f"{list(model_env.observation_spec.keys(True, True))}); pass "
                "model_observation_key=<its key> (observation_key names the real env's key)."
            )
        self.obs_dtype = obs_spec.dtype
        self.obs_dim = int(obs_spec.shape[-1])
        self._low = low.to(self._device, torch.float32)
        self._high = high.to(self._device, torch.float32)
        common = dict(
            num_candidates=num_candidates,
            top_k=top_k,
            optim_steps=optim_steps,
            alpha=alpha,
            init_std=init_std,
            min_std=min_std,
            generator=self.generator,
            device=self._device,
        )
        if optimizer == "cem":
            self.optimizer: CEMOptimizer = CEMOptimizer(
                self.action_dim,
                self.planning_horizon,
                return_mode=return_mode or "mean",
                **common,
            )
        else:
            self.optimizer = ICEMOptimizer(
                self.action_dim,
                self.planning_horizon,
                return_mode=return_mode or "best",
                beta=beta,
                population_decay=population_decay,
                keep_top_fraction=keep_top_fraction,
                **common,
            )
        self._plan: torch.Tensor | None = None  # [B, H, A] normalised
        self._top: torch.Tensor | None = None  # [B, K, H, A] normalised (iCEM's carry-over)
        self.last_info: dict[str, Any] = {}
        self.total_model_rows = 0

    # -- public helpers ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (call at every episode start)."""
        self._plan = None
        self._top = None

    @property
    def last_plan(self) -> torch.Tensor | None:
        """The last call's solution `[B, H, A]` in normalised units (a copy; ``None`` after
        :meth:`reset`); ``last_plan[:, 0]`` is the action it emitted. Pass it with the call's
        observation to :meth:`evaluate_plan`."""
        return None if self._plan is None else self._plan.clone()

    def warm_start_state(self) -> dict[str, Any]:
        """The state the next call starts from: the previous plan ``[B, H, A]``, iCEM's
        carried top candidates ``[B, K, H, A]`` (normalised units; ``None`` after
        :meth:`reset`) and the sampling generator's state. With :meth:`load_warm_start_state`
        a checkpointed planner plans the same actions as the original."""
        return {
            "plan": None if self._plan is None else self._plan.detach().cpu(),
            "top": None if self._top is None else self._top.detach().cpu(),
            "generator": self.generator.get_state(),
            "total_model_rows": self.total_model_rows,
        }

    def load_warm_start_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`warm_start_state`'s output (same device type as it was saved on)."""
        self._plan = None if state["plan"] is None else state["plan"].to(self._device)
        self._top = None if state["top"] is None else state["top"].to(self._device)
        self.generator.set_state(state["generator"])
        self.total_model_rows = int(state["total_model_rows"])

    def settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-friendly) that reproduce this planner's behaviour."""
        opt = self.optimizer
        out = dict(
            discount=self.discount,
            planning_horizon=self.planning_horizon,
            optim_steps=self.optim_steps,
            num_candidates=self.num_candidates,
            top_k=self.top_k,
            num_particles=self.num_particles,
            propagation=self.propagation,
            objective=self.objective.kind,
            alpha=self.alpha,
            optimizer=self.optimizer_name,
            risk_coef=self.objective.risk_coef,
            cvar_level=self.objective.cvar_level,
            epistemic_coef=self.objective.epistemic_coef,
            disagreement_coef=self.disagreement_coef,
            init_std=opt.init_std,
            min_std=opt.min_std,
            return_mode=opt.return_mode,
            warm_start=self.warm_start,
            on_nonfinite=self.on_nonfinite,
            seed=self.seed,
        )
        if isinstance(opt, ICEMOptimizer):
            out.update(
                beta=opt.beta,
                population_decay=opt.population_decay,
                keep_top_fraction=opt.keep_top_fraction,
            )
        return out

    def to_env_units(self, u: torch.Tensor) -> torch.Tensor:
        """Normalised actions ``[..., A]`` in ``[-1, 1]`` -> the env's units."""
        return self._low + (u.to(self._low.dtype) + 1.0) * 0.5 * (self._high - self._low)

    def to_normalised(self, action: torch.Tensor) -> torch.Tensor:
        """Env-unit actions ``[..., A]`` -> ``[-1, 1]``."""
        return (2.0 * (action.to(self._low.dtype) - self._low) / (self._high - self._low)) - 1.0

    # -- scoring -----------------------------------------------------------------------------
    def _elite_ids(self) -> torch.Tensor:
        # Long [E_elite]: the members particles are spread over ([0] without an ensemble).
        if not self._has_members:
            return torch.zeros(1, dtype=torch.long, device=self._device)
        return self._base_env.elite_ids.to(self._device, torch.long)

    def _initial_members(
        self, n_rows: int, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Member id per particle row for ``n_rows = B * N * P`` rows (and ``[P]`` ids)."""
        elites = self._elite_ids()
        # Even split of each candidate's particles over the elites, rotated by a random
        # offset per call; every candidate gets the same split (common random numbers).
        g = self.generator if generator is None else generator
        offset = int(torch.randint(elites.numel(), (1,), generator=g).item())
        per_particle = elites[
            (torch.arange(self.num_particles, device=elites.device) + offset) % elites.numel()
        ]
        return per_particle.repeat(n_rows // self.num_particles), per_particle

    def particle_returns(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Particle returns of action sequences.

        Args:
            obs (Tensor): ``[B, obs_dim]`` start states (model dtype).
            actions (Tensor): ``[B, N, H, A]`` in the env's units.

        Returns:
            ``(returns [B, N, P], members [P])``: float32 returns and the starting member of
            each particle (TS∞: its member for the whole horizon).
        """
        if not self._fast:
            return self._rollout_env(obs, actions, obs.shape[:1])
        returns, members, _ = self._rollout(obs, actions, with_disagreement=False)
        return returns, members

    def _rollout(
        self, obs: torch.Tensor, actions: torch.Tensor, with_disagreement: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        # The fast path: particle_returns plus, with ``with_disagreement``, the summed
        # disagreement [B, N] along each candidate's nominal (elite-mean) trajectory.
        b, n, h, a = actions.shape
        p = self.num_particles
        rows = b * n * p
        env = self._base_env
        state = obs[:, None, None, :].expand(b, n, p, obs.shape[-1]).reshape(rows, -1)
        member, particle_members = self._initial_members(rows)
        done = torch.zeros(rows, dtype=torch.bool, device=obs.device)
        returns = torch.zeros(rows, dtype=torch.float32, device=obs.device)
        act = actions.to(self.obs_dtype)
        dtype = self.autocast_dtype
        penalty = None
        if with_disagreement:
            nominal = obs[:, None, :].expand(b, n, obs.shape[-1]).reshape(b * n, -1)
            nominal_done = torch.zeros(b * n, dtype=torch.bool, device=obs.device)
            penalty = torch.zeros(b * n, dtype=torch.float32, device=obs.device)
        for t in range(h):
            step_action = act[:, :, None, t, :].expand(b, n, p, a).reshape(rows, a)
            state, reward, terminated, member = env.step_tensors(
                state, step_action, member, done, propagation=self.propagation, dtype=dtype
            )
            reward = reward.reshape(rows).float()
            if self.discount != 1.0:
                reward = reward * self.discount**t
            # Dead particles add nothing (also if the model returned NaN for them).
            returns = returns + torch.where(done, torch.zeros_like(reward), reward)
            done = done | terminated.reshape(rows).to(torch.bool)
            state = state.to(self.obs_dtype)
            if penalty is not None:
                nominal, _, term, spread = env.nominal_step(
                    nominal, act[:, :, t, :].reshape(b * n, a), nominal_done, dtype=dtype
                )
                penalty = penalty + spread.reshape(b * n).float()
                nominal_done = nominal_done | term.reshape(b * n).to(torch.bool)
                nominal = nominal.to(self.obs_dtype)
        self.total_model_rows += rows * h
        if self.terminal_value is not None:
            returns = self._add_terminal_value(returns, state, done, h)
        if penalty is not None:
            self.total_model_rows += b * n * h * self._elite_ids().numel()
            penalty = penalty.view(b, n)
        return returns.view(b, n, p), particle_members, penalty

    def _value_of(self, state: torch.Tensor) -> torch.Tensor:
        """``V(state)`` `[rows]` float32 of the horizon's states `[rows, o]`."""
        fn = self.terminal_value
        if isinstance(fn, TensorDictModuleBase):
            td = TensorDict({fn.in_keys[0]: state}, batch_size=state.shape[:1])
            value = fn(td).get(fn.out_keys[0])
        else:
            value = fn(state)  # type: ignore[misc]
        value = torch.as_tensor(value)
        if value.shape == (*state.shape[:1], 1):
            value = value.squeeze(-1)
        if value.shape != state.shape[:1]:
            raise ValueError(
                f"terminal_value mapped states {tuple(state.shape)} to {tuple(value.shape)}; "
                f"it must return [N] or [N, 1] values for [N, o] states."
            )
        return value.to(state.device, torch.float32)

    def _add_terminal_value(
        self, returns: torch.Tensor, state: torch.Tensor, done: torch.Tensor, h: int
    ) -> torch.Tensor:
        # returns, done: [rows]; state: [rows, o] at the horizon. Terminated particles get
        # nothing (their state after the terminal step is not a state the value knows).
        value = self._value_of(state.float()) * self.discount**h
        value = torch.where(done, torch.zeros_like(value), value)
        self._terminal_stats = [value.detach(), returns.detach()]
        return returns + value

    def _rollout_env(
        self, obs: torch.Tensor, actions: torch.Tensor, batch_shape: torch.Size
    ) -> tuple[torch.Tensor, torch.Tensor]:
        # The tensordict path: reset and step the (transformed) env itself, so that every
        # transform acts on the particles as it would on any rollout. No auto-resets (a
        # TransformedEnv's rollout would restart done rows): returns stop at the first done.
        b, n, h, a = actions.shape
        p = self.num_particles
        rows = b * n * p
        env = self.env
        if env.batch_locked:
            raise ValueError(
                f"{type(env).__name__} is batch-locked: candidates x particles cannot be added "
                "as a batch dim. Plan on a ModelEnv (never batch-locked)."
            )
        lead = (*batch_shape, n * p)
        start = obs[:, None, :].expand(b, n * p, self.obs_dim).reshape(*lead, self.obs_dim)
        td = TensorDict({self.model_observation_key: start}, batch_size=lead,
                        device=self._device)
        member, particle_members = self._initial_members(rows)
        if self._has_members:
            td.set("member", member.reshape(lead))
        # Every other declared state entry (e.g. RewardSum's episode_reward) starts at zero
        # with the particles' batch: some transforms would otherwise build it at the env's
        # batch size in reset, which an unbatched env does not have.
        for key, spec in env.state_spec.items(True, True):
            if key not in td.keys(True, True):
                td.set(key, spec.zero(torch.Size(lead)))
        act = actions[:, :, None].expand(b, n, p, h, a).reshape(*lead, h, a).to(self.action_dtype)
        returns = torch.zeros(rows, dtype=torch.float32, device=self._device)
        done = torch.zeros(rows, dtype=torch.bool, device=self._device)
        with self._autocast():
            td = env.reset(td)
            for t in range(h):
                td.set(self.action_key, act[..., t, :])
                td = env.step(td)
                reward = td.get(("next", env.reward_key)).reshape(rows).float()
                if self.discount != 1.0:
                    reward = reward * self.discount**t
                # A particle's reward counts up to and including its first done step.
                returns = returns + torch.where(done, torch.zeros_like(reward), reward)
                for key in env.done_keys:
                    done = done | td.get(("next", key)).reshape(rows).to(torch.bool)
                td = step_mdp(td, reward_keys=env.reward_keys, done_keys=env.done_keys,
                              action_keys=env.action_keys)
        self.total_model_rows += rows * h
        if self.terminal_value is not None:
            state = td.get(self.model_observation_key).reshape(rows, -1)
            returns = self._add_terminal_value(returns, state, done, h)
        return returns.view(b, n, p), particle_members

    @torch.no_grad()
    def evaluate_plan(
        self,
        observation: torch.Tensor,
        plan: torch.Tensor | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> PlanEvaluation:
        """Roll the chosen plan out with ``num_particles`` particles, recording every step.

        What the planner believed about the plan it executed: the decision lens compares
        :attr:`PlanEvaluation.first_reward` (the predicted reward of the executed action)
        with the real reward, and the particle states with the model's training support
        (:mod:`torchrl_mbrl.diagnostics.lenses`). The particles are propagated as in planning (same
        propagation, the same even split over the elite members) but draw from
        ``generator``: pass a generator of your own and the planner's, the model env's and
        the model's streams do not move, so evaluating leaves the run unchanged. The
        evaluation's model rows are not counted in :attr:`total_model_rows`.

        Args:
            observation (Tensor): `[o]` or `[B, o]` the state(s) the plan starts from (the
                observation of the last call).
            plan (Tensor, optional): `[B, H, A]` (or `[H, A]`) in normalised units
                ``[-1, 1]``; default the last call's solution.

        Keyword Args:
            generator (torch.Generator, optional): member and noise draws (default: the
                planner's own, which then moves); on the model env's device.

        Returns:
            PlanEvaluation with ``B`` rows.

        Raises:
            ValueError: no plan yet, or a model env planned on the tensordict path (the
                evaluation uses ``step_tensors``: a bare :class:`~torchrl_mbrl.envs.ModelEnv`).
        """
        if not self._fast:
            raise ValueError(
                "evaluate_plan steps the model env with step_tensors; plan on a bare "
                "torchrl_mbrl.envs.ModelEnv (no transforms stacked on it)."
            )
        if plan is None:
            if self._plan is None:
                raise ValueError("evaluate_plan: no plan yet; call the planner first.")
            plan = self._plan
        if plan.dim() == 2:
            plan = plan.unsqueeze(0)
        obs = observation.reshape(-1, self.obs_dim).to(self._device, self.obs_dtype)
        if plan.shape[0] != obs.shape[0]:
            raise ValueError(
                f"evaluate_plan: {obs.shape[0]} start states for a plan of batch {plan.shape[0]}."
            )
        b, h, a = plan.shape
        p = self.num_particles
        rows = b * p
        actions = self.to_env_units(plan.clamp(-1.0, 1.0)).clamp(self._low, self._high)
        act = actions.to(self.obs_dtype)
        state = obs[:, None, :].expand(b, p, self.obs_dim).reshape(rows, -1)
        member, particle_members = self._initial_members(rows, generator)
        done = torch.zeros(rows, dtype=torch.bool, device=obs.device)
        states, rewards, dones = [state], [], []
        for t in range(h):
            step_action = act[:, None, t, :].expand(b, p, a).reshape(rows, a)
            state, reward, terminated, member = self._base_env.step_tensors(
                state, step_action, member, done, propagation=self.propagation,
                dtype=self.autocast_dtype, generator=generator,
            )
            reward = reward.reshape(rows).float()
            rewards.append(torch.where(done, torch.zeros_like(reward), reward))
            done = done | terminated.reshape(rows).to(torch.bool)
            state = state.to(self.obs_dtype)
            states.append(state)
            dones.append(done)
        return PlanEvaluation(
            actions=actions,
            states=torch.stack(states, 1).view(b, p, h + 1, self.obs_dim),
            rewards=torch.stack(rewards, 1).view(b, p, h),
            done=torch.stack(dones, 1).view(b, p, h),
            members=particle_members,
        )

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        device_type = self._device.type if self._device is not None else "cpu"
        return torch.autocast(device_type, dtype=self.autocast_dtype)

    def _score_fn(self, obs: torch.Tensor, batch_shape: torch.Size):
        def score(u: torch.Tensor) -> torch.Tensor:
            actions = self.to_env_units(u)
            penalty = None
            if self._fast:
                returns, members, penalty = self._rollout(
                    obs, actions, with_disagreement=self.disagreement_coef > 0.0
                )
            else:
                returns, members = self._rollout_env(obs, actions, batch_shape)
            score = self.objective(returns, members if self.objective.needs_members else None)
            if penalty is not None:
                score = sanitize_scores(score - self.disagreement_coef * penalty)
            return score

        return score

    # -- warm start --------------------------------------------------------------------------
    def _reset_rows(self, td: TensorDictBase, batch: int) -> torch.Tensor | None:
        """Bool ``[B]`` of rows at an episode start, from ``is_init``/``step_count``."""
        flags = None
        for key, test in (
            ("is_init", lambda x: x.to(torch.bool)),
            ("step_count", lambda x: x == 0),
        ):
            value = td.get(key, None)
            if value is not None:
                f = test(value).reshape(batch, -1).any(dim=-1).to(self._device or "cpu")
                flags = f if flags is None else flags | f
        return flags

    def _initial_mean(self, td: TensorDictBase, batch: int) -> torch.Tensor:
        h, a = self.planning_horizon, self.action_dim
        centre = torch.zeros(batch, h, a, dtype=torch.float32, device=self._device)
        if not self.warm_start or self._plan is None or self._plan.shape[0] != batch:
            self._top = None
            return centre
        shifted = torch.cat([self._plan[:, 1:], torch.zeros_like(self._plan[:, :1])], dim=1)
        rows = self._reset_rows(td, batch)
        if rows is not None and rows.any():
            shifted = torch.where(rows[:, None, None], centre, shifted)
            if self._top is not None and isinstance(self.optimizer, ICEMOptimizer):
                fresh = self.optimizer.sample(
                    centre, torch.full_like(centre, self.optimizer.init_std), self._top.shape[1]
                )
                self._top = torch.where(rows[:, None, None, None], fresh, self._top)
        return shifted

    # -- MPCPlannerBase API --------------------------------------------------------------------
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The first action ``[*td.batch_size, A]`` of the optimised sequence (env units)."""
        start = time.perf_counter()
        obs = td.get(self.observation_key, None)
        if obs is None:
            raise KeyError(
                f"PETSPlanner reads the real observation from {self.observation_key!r}, which "
                f"the input lacks (keys: {list(td.keys(True, True))}); pass "
                "observation_key=<the real env's key>."
            )
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation {self.observation_key!r} has last dim {obs.shape[-1]}, the model "
                f"env's {self.model_observation_key!r} has {self.obs_dim}. For a goal env from "
                "a plain GymEnv, flatten its goal keys first (torchrl_mbrl.envs.FlattenGoal) and "
                "pass observation_key=<the flattened key>."
            )
        batch_shape = obs.shape[:-1]
        obs = obs.reshape(-1, self.obs_dim).to(device=self._device, dtype=self.obs_dtype)
        if not torch.isfinite(obs).all():
            raise NonFiniteError(
                "PETSPlanner got a non-finite observation; check the env/wrappers."
            )
        batch = obs.shape[0]
        init_mean = self._initial_mean(td, batch)
        prev = None
        if isinstance(self.optimizer, ICEMOptimizer) and self._top is not None:
            prev = self.optimizer.shift_top_candidates(self._top)
        rows_before = self.total_model_rows
        with torch.no_grad():
            result: OptimResult = self.optimizer.optimize(
                self._score_fn(obs, batch_shape), init_mean, prev_top=prev
            )
        solution = result.solution.clamp(-1.0, 1.0)
        failed = ~torch.isfinite(result.best_score)
        if bool(failed.any()):
            message = (
                f"PETSPlanner: every candidate's score was non-finite on {int(failed.sum())} of "
                f"{batch} batch rows ({result.num_evaluated} candidates each): the model's "
                "rollouts are NaN/inf (NaN weights, or states far outside the training data)."
            )
            if self.on_nonfinite == "raise":
                raise NonFiniteError(
                    message + " Refit the model on finite data, or pass "
                    "on_nonfinite='previous_plan' to execute the previous plan instead."
                )
            warnings.warn(message + " Executing the previous plan (shifted).", RuntimeWarning,
                          stacklevel=3)
            solution = torch.where(failed[:, None, None], init_mean, solution)
        self._plan = solution.detach()
        self._top = result.top_candidates.detach()
        action = self.to_env_units(solution[:, 0]).clamp(self._low, self._high)
        self.last_info = dict(
            plan_time_s=time.perf_counter() - start,
            num_evaluated=result.num_evaluated,
            model_rows=self.total_model_rows - rows_before,
            best_score=_to_float(result.best_score),
            top_score_mean=_to_float(result.top_score_mean),
            proposal_std=float(result.std.mean()),
            path="step_tensors" if self._fast else "rollout",
            fallback_rows=int(failed.sum()),
        )
        if self.terminal_value is not None and self._terminal_stats:
            value, reward_return = self._terminal_stats
            v_abs, r_abs = value.abs().nanmean(), reward_return.abs().nanmean()
            self.last_info["terminal_value"] = float(value.nanmean())
            self.last_info["terminal_share"] = float(v_abs / (v_abs + r_abs).clamp_min(1e-12))
        return action.reshape(*batch_shape, self.action_dim).to(self.action_dtype)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.settings().items())


def _unwrap(env: EnvBase) -> tuple[EnvBase, bool]:
    # (the env under any TransformedEnv layers, whether a transform is stacked on it)
    stacked = False
    while isinstance(env, TransformedEnv):
        empty = isinstance(env.transform, Compose) and len(env.transform) == 0
        stacked = stacked or not empty
        env = env.base_env
    return env, stacked


def _to_float(x: torch.Tensor) -> float:
    x = x.float()
    finite = x[torch.isfinite(x)]
    return float(finite.mean()) if finite.numel() else math.nan
