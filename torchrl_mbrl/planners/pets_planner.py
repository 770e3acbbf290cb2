"""PETS's planner: CEM/iCEM over action sequences scored by particles through the ensemble."""

from __future__ import annotations

import math
import time
import warnings
from typing import TYPE_CHECKING, Any

import torch
from tensordict import TensorDictBase
from torchrl.modules.planners import MPCPlannerBase

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.models.dynamics import PROPAGATIONS
from torchrl_mbrl.planners.config import PlannerConfig
from torchrl_mbrl.planners.objectives import ParticleObjective, sanitize_scores
from torchrl_mbrl.planners.optimizers import OptimResult, TrajectoryOptimizer, make_optimizer
from torchrl_mbrl.planners.rollout import ParticleRollout, PlanEvaluation, TerminalValue

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = ["ON_NONFINITE", "PROPAGATIONS", "PETSPlanner", "PlanEvaluation"]

#: What :class:`PETSPlanner` does when every candidate's score is non-finite.
ON_NONFINITE = ("raise", "previous_plan")

_CFG = PlannerConfig()  # the keyword defaults below (the PETS paper's setting) live there

# The flat-keyword convenience: settings that build the optimiser and the objective.
_OPTIMIZER_SETTINGS = (
    "planning_horizon", "optim_steps", "num_candidates", "top_k", "alpha", "init_std",
    "min_std", "return_mode", "beta", "population_decay", "keep_top_fraction",
)
_OBJECTIVE_SETTINGS = ("risk_coef", "cvar_level", "epistemic_coef")


class PETSPlanner(MPCPlannerBase):
    """Model-predictive control with probabilistic ensembles and trajectory sampling (PETS).

    At each call the planner searches action sequences ``[H, A]`` with its ``optimizer``
    (CEM or iCEM, a :class:`~torchrl_mbrl.planners.TrajectoryOptimizer` object) and returns
    the first action of the result. Each candidate sequence is
    scored from its own ``num_particles`` state particles started at the observed state and
    propagated through the learned ensemble: candidates, particles and ensemble members are
    three different things. With ``propagation="tsinf"`` each particle keeps one elite
    member for the whole horizon (members are spread evenly over a candidate's particles,
    the same split for every candidate); with ``"ts1"`` the model draws a fresh member for
    every particle at every step; ``"expectation"`` propagates the ensemble's mean (no
    sampling). All ``num_candidates x num_particles`` particles advance in one batched model
    call per time step. A particle stops accruing reward after its first ``done`` step (that
    step's reward still counts).

    The particles are rolled out by :class:`~torchrl_mbrl.planners.ParticleRollout`. Two
    paths, one result: over a bare :class:`~torchrl_mbrl.envs.ModelEnv` (or an env with the
    same ``step_tensors``/``elite_ids`` interface) the rollouts call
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
            ``elite_ids`` (:class:`~torchrl_mbrl.planners.rollout.TensorStepEnv`, as
            :class:`~torchrl_mbrl.envs.ModelEnv` has them).
        optimizer (TrajectoryOptimizer or str): the action-sequence optimiser, e.g.
            ``ICEMOptimizer(action_dim, horizon, ...)`` (the planning horizon is its
            ``horizon``); an optimiser without a ``generator`` gets the planner's. Or a name,
            ``"cem"`` (default) or ``"icem"``, built by
            :func:`~torchrl_mbrl.planners.make_optimizer` from the flat settings below.
        objective (ParticleObjective or str): the score of a candidate over its particle
            returns, or its kind: ``"mean"`` (PETS, default), ``"mean_std"``, ``"cvar"`` or
            ``"worst"``, built with the flat settings below.

    Keyword Args:
        num_particles (int): particles per candidate. Every default is the PETS paper's
            setting, declared once in :class:`~torchrl_mbrl.planners.PlannerConfig`
            (``PETSPlanner(model_env, **PlannerConfig().planner_kwargs())`` is the default
            planner).
        propagation (str): ``"tsinf"`` (TS∞), ``"ts1"`` or ``"expectation"``.
        disagreement_coef (float): weight (``>= 0``) of the nominal trajectory's summed
            next-state disagreement subtracted from each candidate's score; 0 (default)
            disables it and its extra model rows.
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
        seed (int, optional): seed of the planner's sampling generator (not with an
            optimiser that has its own generator).
        observation_key (NestedKey): where the real env's observation is read.
        model_observation_key (NestedKey): the model env's observation/state key (default
            ``"observation"``); its spec gives the observation size and dtype.
        action_key (NestedKey): where the action is written.
        **settings: the flat-keyword convenience, used only with an optimiser or objective
            given by name: ``planning_horizon`` (``H``), ``optim_steps`` (CEM iterations per
            action), ``num_candidates`` (sequences per iteration; iCEM: of the first one),
            ``top_k`` (CEM's "elites": the candidates the proposal is refitted to; not the
            ensemble's elite members), ``alpha`` (CEM momentum), ``init_std`` and
            ``min_std`` (proposal std, units of half the action range), ``return_mode``
            (``"mean"``: CEM's default, ``"best"``: iCEM's), iCEM's ``beta``,
            ``population_decay`` and ``keep_top_fraction`` (``keep_elites_fraction`` is its
            deprecated name), as :func:`~torchrl_mbrl.planners.make_optimizer` takes them;
            and the objective's ``risk_coef`` (lambda of ``"mean_std"``), ``cvar_level``
            (tail fraction of ``"cvar"``) and ``epistemic_coef`` (the ensemble-disagreement
            term, needs ``"tsinf"``), as :class:`~torchrl_mbrl.planners.ParticleObjective`
            takes them.

    Attributes:
        optimizer (TrajectoryOptimizer): the optimiser; ``planning_horizon``,
            ``optim_steps``, ``num_candidates``, ``top_k`` and ``alpha`` read its settings.
        objective (ParticleObjective): the candidate score.
        rollout (ParticleRollout): the particle rollout through ``model_env``.
        generator (torch.Generator): the optimiser's and the particles' member draws.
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

        The same planner from its objects (mbrl-lib style):

        >>> from torchrl_mbrl.planners import CEMOptimizer, ParticleObjective
        >>> cem = CEMOptimizer(1, 5, num_candidates=20, top_k=4, optim_steps=2)
        >>> same = PETSPlanner(model_env, cem, ParticleObjective("mean"), num_particles=4,
        ...                    seed=0)
        >>> same.settings() == PETSPlanner(model_env, planning_horizon=5, optim_steps=2,
        ...     num_candidates=20, top_k=4, num_particles=4, seed=0).settings()
        True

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
        optimizer: TrajectoryOptimizer | str = _CFG.optimizer,
        objective: ParticleObjective | str = _CFG.objective,
        *,
        num_particles: int = _CFG.num_particles,
        propagation: str = _CFG.propagation,
        disagreement_coef: float = _CFG.disagreement_coef,
        warm_start: bool = _CFG.warm_start,
        autocast_dtype: torch.dtype | None = None,
        on_nonfinite: str = _CFG.planner_on_nonfinite,
        terminal_value: TerminalValue | None = None,
        discount: float = 1.0,
        seed: int | None = None,
        observation_key: Any = "observation",
        model_observation_key: Any = "observation",
        action_key: Any = "action",
        **settings: Any,
    ) -> None:
        super().__init__(env=model_env, action_key=action_key)
        # The planner reads only the real observation (ModelEnv's "member" is model state).
        self.in_keys = [observation_key]
        self.observation_key = observation_key
        self.rollout = ParticleRollout(
            model_env, num_particles=num_particles, model_observation_key=model_observation_key,
            action_key=action_key,
        )
        self._device = self.rollout.device
        self._low, self._high = self.rollout.action_low, self.rollout.action_high
        # MPCPlannerBase projects the output with action_spec: the per-row spec, so that any
        # input batch shape (not only the model env's batch_size) gets its own action.
        self.action_spec = self.rollout.action_spec
        self.propagation = propagation
        self.disagreement_coef = float(disagreement_coef)
        self.warm_start = bool(warm_start)
        self.autocast_dtype = autocast_dtype
        self.on_nonfinite = on_nonfinite
        self.terminal_value = terminal_value
        self.discount = float(discount)
        self.seed = seed
        self.optimizer, self.objective, self.generator = self._build(
            optimizer, objective, seed, settings
        )
        self._check()
        self._terminal_stats: list[torch.Tensor] = []
        self._plan: torch.Tensor | None = None  # [B, H, A] normalised
        self._top: torch.Tensor | None = None  # [B, K, H, A] normalised (iCEM's carry-over)
        self.last_info: dict[str, Any] = {}
        self.total_model_rows = 0

    def _build(
        self,
        optimizer: TrajectoryOptimizer | str,
        objective: ParticleObjective | str,
        seed: int | None,
        settings: dict[str, Any],
    ) -> tuple[TrajectoryOptimizer, ParticleObjective, torch.Generator]:
        # The flat-keyword convenience: build what was given by name from ``settings``.
        unknown = set(settings) - {*_OPTIMIZER_SETTINGS, *_OBJECTIVE_SETTINGS,
                                   "keep_elites_fraction"}
        if unknown:
            raise TypeError(f"PETSPlanner got unexpected keyword argument(s) {sorted(unknown)}.")
        if "keep_elites_fraction" in settings:
            old = settings.pop("keep_elites_fraction")
            if old is not None:
                warnings.warn(
                    "keep_elites_fraction is deprecated; use keep_top_fraction (CEM's top "
                    "candidates, not the ensemble's elite members).",
                    DeprecationWarning,
                    stacklevel=3,
                )
                settings["keep_top_fraction"] = old
        opt_settings = {k: v for k, v in settings.items() if k in _OPTIMIZER_SETTINGS}
        obj_settings = {k: v for k, v in settings.items() if k in _OBJECTIVE_SETTINGS}
        if isinstance(objective, str):
            objective = ParticleObjective(objective, **obj_settings)
        elif obj_settings:
            raise TypeError(f"{sorted(obj_settings)} are settings of the objective; give them "
                            "to the ParticleObjective you pass.")
        if isinstance(optimizer, TrajectoryOptimizer):
            if opt_settings:
                raise TypeError(f"{sorted(opt_settings)} are settings of the optimizer; give "
                                "them to the optimizer you pass.")
            if optimizer.generator is not None and seed is not None:
                raise ValueError("the optimizer has its own generator: seed it, not the planner.")
            generator = optimizer.generator
        else:
            generator = None
        if generator is None:
            generator = torch.Generator(device=self._device or "cpu")
            generator.manual_seed(int(seed) if seed is not None else torch.seed() % 2**63)
        if isinstance(optimizer, TrajectoryOptimizer):
            optimizer.generator = generator
        else:
            optimizer = make_optimizer(optimizer, self.rollout.action_dim, generator=generator,
                                       device=self._device, **opt_settings)
        return optimizer, objective, generator

    def _check(self) -> None:
        # What no single object can check alone: the optimiser, objective, env and settings
        # must fit together.
        if self.propagation not in PROPAGATIONS:
            raise ValueError(
                f"propagation must be one of {PROPAGATIONS}, got {self.propagation!r}."
            )
        if self.on_nonfinite not in ON_NONFINITE:
            raise ValueError(
                f"on_nonfinite must be one of {ON_NONFINITE}, got {self.on_nonfinite!r}."
            )
        if self.optimizer.action_dim != self.rollout.action_dim:
            raise ValueError(
                f"the optimizer plans {self.optimizer.action_dim}-dim actions, the model env "
                f"has {self.rollout.action_dim}."
            )
        if self.objective.needs_members and self.propagation != "tsinf":
            raise ValueError(
                "epistemic_coef != 0 compares the returns of particles that keep different "
                "ensemble members; it needs propagation='tsinf'."
            )
        coef = self.disagreement_coef
        if not (math.isfinite(coef) and coef >= 0.0):
            raise ValueError(f"disagreement_coef must be finite and >= 0, got {coef}.")
        if coef > 0.0 and not self.rollout.supports_nominal:
            raise ValueError(
                "disagreement_coef > 0 needs model_env.nominal_step(obs, action, done) on a "
                "bare torchrl_mbrl.envs.ModelEnv (no transforms stacked on it)."
            )
        if self.objective.needs_members and not self.rollout.has_members:
            raise ValueError(
                "epistemic_coef != 0 needs particles with ensemble members (a ModelEnv)."
            )
        self.rollout.check_propagation(self.propagation)
        if not (math.isfinite(self.discount) and 0.0 < self.discount <= 1.0):
            raise ValueError(f"discount must be in (0, 1], got {self.discount}.")
        if self.terminal_value is not None and not callable(self.terminal_value):
            raise TypeError(
                "terminal_value must be a callable [*, o] -> [*] or a TensorDictModule, got "
                f"{type(self.terminal_value).__name__}."
            )

    # -- read-only views of the objects' settings (one source of truth: the objects) --------
    planning_horizon = property(lambda self: self.optimizer.horizon, doc="``H``.")
    optim_steps = property(lambda self: self.optimizer.settings()["optim_steps"],
                           doc="Optimiser iterations per action.")
    num_candidates = property(lambda self: self.optimizer.settings()["num_candidates"],
                              doc="Sequences per iteration (iCEM: of the first one).")
    top_k = property(lambda self: self.optimizer.settings()["top_k"],
                     doc="Top candidates the proposal is refitted to.")
    alpha = property(lambda self: self.optimizer.settings()["alpha"], doc="CEM momentum.")
    optimizer_name = property(lambda self: self.optimizer.name, doc='``"cem"`` or ``"icem"``.')
    num_particles = property(lambda self: self.rollout.num_particles, doc="``P``.")
    model_observation_key = property(lambda self: self.rollout.model_observation_key,
                                     doc="The model env's observation/state key.")
    obs_dim = property(lambda self: self.rollout.obs_dim, doc="``o``.")
    obs_dtype = property(lambda self: self.rollout.obs_dtype, doc="The model's obs dtype.")
    action_dim = property(lambda self: self.rollout.action_dim, doc="``A``.")
    action_dtype = property(lambda self: self.rollout.action_dtype,
                            doc="The model env's (and the emitted action's) dtype.")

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
        """The constructor settings (JSON-friendly) that reproduce this planner's behaviour:
        the flat keywords, the optimiser's and the objective's included."""
        opt = self.optimizer.settings()
        out = dict(
            discount=self.discount,
            planning_horizon=opt.pop("planning_horizon"),
            optim_steps=opt.pop("optim_steps"),
            num_candidates=opt.pop("num_candidates"),
            top_k=opt.pop("top_k"),
            num_particles=self.num_particles,
            propagation=self.propagation,
            objective=self.objective.kind,
            alpha=opt.pop("alpha"),
            optimizer=self.optimizer.name,
            risk_coef=self.objective.risk_coef,
            cvar_level=self.objective.cvar_level,
            epistemic_coef=self.objective.epistemic_coef,
            disagreement_coef=self.disagreement_coef,
            init_std=opt.pop("init_std"),
            min_std=opt.pop("min_std"),
            return_mode=opt.pop("return_mode"),
            warm_start=self.warm_start,
            on_nonfinite=self.on_nonfinite,
            seed=self.seed,
        )
        out.update(opt)  # the optimiser's own (iCEM's beta, population_decay, ...)
        return out

    def to_env_units(self, u: torch.Tensor) -> torch.Tensor:
        """Normalised actions ``[..., A]`` in ``[-1, 1]`` -> the env's units."""
        return self._low + (u.to(self._low.dtype) + 1.0) * 0.5 * (self._high - self._low)

    def to_normalised(self, action: torch.Tensor) -> torch.Tensor:
        """Env-unit actions ``[..., A]`` -> ``[-1, 1]``."""
        return (2.0 * (action.to(self._low.dtype) - self._low) / (self._high - self._low)) - 1.0

    # -- scoring -----------------------------------------------------------------------------
    def particle_returns(
        self, obs: torch.Tensor, actions: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Particle returns of action sequences.

        Args:
            obs (Tensor): ``[B, obs_dim]`` start states (model dtype).
            actions (Tensor): ``[B, N, H, A]`` in the env's units.

        Returns:
            ``(returns [B, N, P], members [P])``: float32 returns (with the terminal value, if
            any) and the starting member of each particle (TS∞: its member for the whole
            horizon).
        """
        returns, members, _ = self._returns(obs, actions, obs.shape[:1], nominal=False)
        return returns, members

    def _returns(
        self, obs: torch.Tensor, actions: torch.Tensor, batch_shape: torch.Size, nominal: bool
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        # The particles' returns [B, N, P] (plus the terminal value), their members [P] and,
        # with ``nominal``, the summed nominal disagreement [B, N]; counts the model rows.
        out = self.rollout(
            obs, actions, propagation=self.propagation, generator=self.generator,
            dtype=self.autocast_dtype, discount=self.discount,
            terminal_value=self.terminal_value, batch_shape=batch_shape, nominal=nominal,
        )
        self.total_model_rows += out.model_rows
        if out.terminal is None:
            return out.returns, out.members, out.disagreement
        self._terminal_stats = [out.terminal.detach().reshape(-1), out.returns.detach().reshape(-1)]
        return out.returns + out.terminal, out.members, out.disagreement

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
        (:mod:`torchrl_mbrl.diagnostics.lenses`). The particles are propagated as in planning
        (the same :class:`~torchrl_mbrl.planners.ParticleRollout`, propagation and even split
        over the elite members) but draw from ``generator``: pass a generator of your own and
        the planner's, the model env's and the model's streams do not move, so evaluating
        leaves the run unchanged. The rewards are undiscounted and carry no terminal value;
        the evaluation's model rows are not counted in :attr:`total_model_rows`.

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
        if not self.rollout.fast:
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
        actions = self.to_env_units(plan.clamp(-1.0, 1.0)).clamp(self._low, self._high)
        out = self.rollout(
            obs, actions[:, None], propagation=self.propagation,
            generator=self.generator if generator is None else generator,
            dtype=self.autocast_dtype, model_generator=generator, record=True,
        )
        assert out.states is not None and out.rewards is not None and out.dones is not None
        return PlanEvaluation(
            actions=actions,
            states=out.states[:, 0],
            rewards=out.rewards[:, 0],
            done=out.dones[:, 0],
            members=out.members,
        )

    def _score_fn(self, obs: torch.Tensor, batch_shape: torch.Size):
        nominal = self.disagreement_coef > 0.0

        def score(u: torch.Tensor) -> torch.Tensor:
            returns, members, penalty = self._returns(
                obs, self.to_env_units(u), batch_shape, nominal=nominal
            )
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
            if self._top is not None:
                self._top = self.optimizer.restart_carry_over(self._top, rows)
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
        prev = None if self._top is None else self.optimizer.carry_over(self._top)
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
            path=self.rollout.path,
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


def _to_float(x: torch.Tensor) -> float:
    x = x.float()
    finite = x[torch.isfinite(x)]
    return float(finite.mean()) if finite.numel() else math.nan
