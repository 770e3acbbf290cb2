"""PETS's planner: CEM/iCEM over action sequences scored by particles through the ensemble."""

from __future__ import annotations

import contextlib
import inspect
import math
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded
from torchrl.modules.planners import MPCPlannerBase

from torchrl_mbrl.planners.objectives import ParticleObjective, sanitize_scores
from torchrl_mbrl.planners.optimizers import CEMOptimizer, ICEMOptimizer, OptimResult

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = ["PROPAGATIONS", "PETSPlanner"]

PROPAGATIONS = ("tsinf", "ts1", "expectation")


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
    call per time step (:meth:`ModelEnv.step_tensors`). A particle stops accruing reward
    after its first ``terminated`` step (that step's reward still counts).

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
        model_env (ModelEnv): a :class:`~torchrl_mbrl.envs.ModelEnv` (or any env exposing a
            bounded ``action_spec``, an ``"observation"`` spec and ``step_tensors``).
        planning_horizon (int): ``H``.
        optim_steps (int): CEM iterations per action.
        num_candidates (int): action sequences per iteration (iCEM: of the first iteration).
        top_k (int): elites per iteration.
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
        keep_elites_fraction (float): iCEM elite carry-over fraction.
        warm_start (bool): shift the previous solution into the next call.
        autocast_dtype (torch.dtype, optional): run the model rollouts under
            ``torch.autocast`` with this dtype (e.g. ``torch.bfloat16`` on CPUs with bf16
            matmul units). Returns are accumulated in float32.
        seed (int, optional): seed of the planner's sampling generator.
        observation_key (NestedKey): where the real observation is read.
        action_key (NestedKey): where the action is written.

    Attributes:
        last_info (dict): about the last call: ``plan_time_s``, ``num_evaluated``
            (candidates scored per batch row), ``model_rows`` (rows pushed through the
            model: particle-steps, plus ``E_elite`` per nominal step), ``best_score``,
            ``elite_score_mean``, ``proposal_std``.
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
        writes ``"action"``.
    """

    def __init__(
        self,
        model_env: EnvBase,
        planning_horizon: int = 15,
        optim_steps: int = 5,
        num_candidates: int = 350,
        top_k: int = 35,
        num_particles: int = 20,
        propagation: str = "tsinf",
        objective: str = "mean",
        alpha: float = 0.1,
        *,
        optimizer: str = "cem",
        risk_coef: float = 1.0,
        cvar_level: float = 0.1,
        epistemic_coef: float = 0.0,
        disagreement_coef: float = 0.0,
        init_std: float = 0.5,
        min_std: float = 0.05,
        return_mode: str | None = None,
        beta: float = 2.0,
        population_decay: float = 1.25,
        keep_elites_fraction: float = 0.3,
        warm_start: bool = True,
        autocast_dtype: torch.dtype | None = None,
        seed: int | None = None,
        observation_key: Any = "observation",
        action_key: Any = "action",
    ) -> None:
        super().__init__(env=model_env, action_key=action_key)
        # The planner reads only the real observation (ModelEnv's "member" is model state).
        self.in_keys = [observation_key]
        self.observation_key = observation_key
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
        if not hasattr(model_env, "step_tensors"):
            raise ValueError(
                "model_env must provide step_tensors(obs, action, member, done) (use "
                "torchrl_mbrl.envs.ModelEnv)."
            )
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
        if disagreement_coef > 0.0 and not hasattr(model_env, "nominal_step"):
            raise ValueError(
                "disagreement_coef > 0 needs model_env.nominal_step(obs, action, done) "
                "(torchrl_mbrl.envs.ModelEnv provides it)."
            )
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
        self.seed = seed
        self._device = torch.device(model_env.device) if model_env.device is not None else None
        self.generator = torch.Generator(device=self._device or "cpu")
        self.generator.manual_seed(int(seed) if seed is not None else torch.seed() % 2**63)
        low = spec.space.low.reshape(-1)
        high = spec.space.high.reshape(-1)
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"action bounds must be finite with high > low, got {low}, {high}.")
        self.action_dim = int(low.numel())
        self.action_dtype = spec.dtype
        obs_spec = model_env.observation_spec[observation_key]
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
                keep_elites_fraction=keep_elites_fraction,
                **common,
            )
        self._step_takes_propagation = (
            "propagation" in inspect.signature(model_env.step_tensors).parameters
        )
        self._plan: torch.Tensor | None = None  # [B, H, A] normalised
        self._elites: torch.Tensor | None = None  # [B, K, H, A] normalised (iCEM)
        self.last_info: dict[str, Any] = {}
        self.total_model_rows = 0

    # -- public helpers ----------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (call at every episode start)."""
        self._plan = None
        self._elites = None

    def settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-friendly) that reproduce this planner's behaviour."""
        opt = self.optimizer
        out = dict(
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
            seed=self.seed,
        )
        if isinstance(opt, ICEMOptimizer):
            out.update(
                beta=opt.beta,
                population_decay=opt.population_decay,
                keep_elites_fraction=opt.keep_elites_fraction,
            )
        return out

    def to_env_units(self, u: torch.Tensor) -> torch.Tensor:
        """Normalised actions ``[..., A]`` in ``[-1, 1]`` -> the env's units."""
        return self._low + (u.to(self._low.dtype) + 1.0) * 0.5 * (self._high - self._low)

    def to_normalised(self, action: torch.Tensor) -> torch.Tensor:
        """Env-unit actions ``[..., A]`` -> ``[-1, 1]``."""
        return (2.0 * (action.to(self._low.dtype) - self._low) / (self._high - self._low)) - 1.0

    # -- scoring -----------------------------------------------------------------------------
    def _initial_members(self, n_rows: int) -> torch.Tensor:
        """Member id per particle row for ``n_rows = B * N * P`` rows (and ``[P]`` ids)."""
        elites = self._elite_ids()
        # Even split of each candidate's particles over the elites, rotated by a random
        # offset per call; every candidate gets the same split (common random numbers).
        offset = int(torch.randint(elites.numel(), (1,), generator=self.generator).item())
        per_particle = elites[
            (torch.arange(self.num_particles, device=elites.device) + offset) % elites.numel()
        ]
        return per_particle.repeat(n_rows // self.num_particles), per_particle

    def _model_step(self, obs, action, member, done):
        if self._step_takes_propagation:
            return self.env.step_tensors(obs, action, member, done, propagation=self.propagation)
        # ModelEnv.step_tensors reads the env's own ``propagation``; the planner's choice
        # wins for the duration of the call.
        env_prop = getattr(self.env, "propagation", None)
        if env_prop is None or env_prop == self.propagation:
            return self.env.step_tensors(obs, action, member, done)
        self.env.propagation = self.propagation
        try:
            return self.env.step_tensors(obs, action, member, done)
        finally:
            self.env.propagation = env_prop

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
        returns, members, _ = self._rollout(obs, actions, with_disagreement=False)
        return returns, members

    def _rollout(
        self, obs: torch.Tensor, actions: torch.Tensor, with_disagreement: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        # particle_returns plus, with ``with_disagreement``, the summed disagreement [B, N]
        # along each candidate's nominal (elite-mean) trajectory.
        b, n, h, a = actions.shape
        p = self.num_particles
        rows = b * n * p
        state = obs[:, None, None, :].expand(b, n, p, obs.shape[-1]).reshape(rows, -1)
        member, particle_members = self._initial_members(rows)
        done = torch.zeros(rows, dtype=torch.bool, device=obs.device)
        returns = torch.zeros(rows, dtype=torch.float32, device=obs.device)
        act = actions.to(self.obs_dtype)
        penalty = None
        if with_disagreement:
            nominal = obs[:, None, :].expand(b, n, obs.shape[-1]).reshape(b * n, -1)
            nominal_done = torch.zeros(b * n, dtype=torch.bool, device=obs.device)
            penalty = torch.zeros(b * n, dtype=torch.float32, device=obs.device)
        with self._autocast():
            for t in range(h):
                step_action = act[:, :, None, t, :].expand(b, n, p, a).reshape(rows, a)
                state, reward, terminated, member = self._model_step(
                    state, step_action, member, done
                )
                reward = reward.reshape(rows).float()
                # Dead particles add nothing (also if the model returned NaN for them).
                returns = returns + torch.where(done, torch.zeros_like(reward), reward)
                done = done | terminated.reshape(rows).to(torch.bool)
                state = state.to(self.obs_dtype)
                if penalty is not None:
                    nominal, _, term, spread = self.env.nominal_step(
                        nominal, act[:, :, t, :].reshape(b * n, a), nominal_done
                    )
                    penalty = penalty + spread.reshape(b * n).float()
                    nominal_done = nominal_done | term.reshape(b * n).to(torch.bool)
                    nominal = nominal.to(self.obs_dtype)
        self.total_model_rows += rows * h
        if penalty is not None:
            self.total_model_rows += b * n * h * self._elite_ids().numel()
            penalty = penalty.view(b, n)
        return returns.view(b, n, p), particle_members, penalty

    def _elite_ids(self) -> torch.Tensor:
        # The model's elite member ids (long [E_elite]); [0] for an env without an ensemble.
        elites = getattr(getattr(self.env, "dynamics_model", None), "elite_indices", None)
        if elites is None:
            elites = torch.zeros(1, dtype=torch.long)
        return elites.to(self._device or "cpu", torch.long)

    def _autocast(self) -> contextlib.AbstractContextManager:
        if self.autocast_dtype is None:
            return contextlib.nullcontext()
        dyn = getattr(self.env, "dynamics_model", None)
        if dyn is not None and hasattr(dyn, "sample_dtype"):
            # Only the ensemble calls should run in low precision, not the task's reward or
            # the state update, so the choice goes through the model's sample_dtype.
            return _swapped(dyn, "sample_dtype", self.autocast_dtype)
        device_type = self._device.type if self._device is not None else "cpu"
        return torch.autocast(device_type, dtype=self.autocast_dtype)

    def _score_fn(self, obs: torch.Tensor):
        def score(u: torch.Tensor) -> torch.Tensor:
            with_disagreement = self.disagreement_coef > 0.0
            returns, members, penalty = self._rollout(obs, self.to_env_units(u), with_disagreement)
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
            self._elites = None
            return centre
        shifted = torch.cat([self._plan[:, 1:], torch.zeros_like(self._plan[:, :1])], dim=1)
        rows = self._reset_rows(td, batch)
        if rows is not None and rows.any():
            shifted = torch.where(rows[:, None, None], centre, shifted)
            if self._elites is not None and isinstance(self.optimizer, ICEMOptimizer):
                fresh = self.optimizer._sample(
                    centre, torch.full_like(centre, self.optimizer.init_std), self._elites.shape[1]
                )
                self._elites = torch.where(rows[:, None, None, None], fresh, self._elites)
        return shifted

    # -- MPCPlannerBase API --------------------------------------------------------------------
    def planning(self, td: TensorDictBase) -> torch.Tensor:
        """The first action ``[*td.batch_size, A]`` of the optimised sequence (env units)."""
        start = time.perf_counter()
        obs = td.get(self.observation_key)
        if obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"observation has last dim {obs.shape[-1]}, the model expects {self.obs_dim}."
            )
        batch_shape = obs.shape[:-1]
        obs = obs.reshape(-1, self.obs_dim).to(device=self._device, dtype=self.obs_dtype)
        if not torch.isfinite(obs).all():
            raise ValueError("PETSPlanner got a non-finite observation; check the env/wrappers.")
        batch = obs.shape[0]
        init_mean = self._initial_mean(td, batch)
        prev = None
        if isinstance(self.optimizer, ICEMOptimizer) and self._elites is not None:
            prev = self.optimizer.shift_elites(self._elites)
        rows_before = self.total_model_rows
        with torch.no_grad():
            result: OptimResult = self.optimizer.optimize(
                self._score_fn(obs), init_mean, prev_elites=prev
            )
        solution = torch.nan_to_num(result.solution, nan=0.0).clamp(-1.0, 1.0)
        self._plan = solution.detach()
        self._elites = result.elites.detach()
        action = self.to_env_units(solution[:, 0]).clamp(self._low, self._high)
        self.last_info = dict(
            plan_time_s=time.perf_counter() - start,
            num_evaluated=result.num_evaluated,
            model_rows=self.total_model_rows - rows_before,
            best_score=_to_float(result.best_score),
            elite_score_mean=_to_float(result.elite_score_mean),
            proposal_std=float(result.std.mean()),
        )
        return action.reshape(*batch_shape, self.action_dim).to(self.action_dtype)

    def extra_repr(self) -> str:
        return ", ".join(f"{k}={v!r}" for k, v in self.settings().items())


@contextlib.contextmanager
def _swapped(obj: Any, name: str, value: Any) -> Iterator[None]:
    old = getattr(obj, name)
    setattr(obj, name, value)
    try:
        yield
    finally:
        setattr(obj, name, old)


def _to_float(x: torch.Tensor) -> float:
    x = x.float()
    finite = x[torch.isfinite(x)]
    return float(finite.mean()) if finite.numel() else math.nan
