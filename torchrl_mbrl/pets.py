"""The PETS loop (collect -> fit the ensemble -> plan each step -> retrain), its config and CLI.

PETS (Chua et al., 2018) = a probabilistic ensemble (:class:`~torchrl_mbrl.models.DynamicsModel`)
+ trajectory sampling (:class:`~torchrl_mbrl.envs.ModelEnv`) + CEM
(:class:`~torchrl_mbrl.planners.PETSPlanner`) + receding-horizon control. The reward and
termination are the task's known functions (:func:`~torchrl_mbrl.envs.get_task`); the
ensemble learns only the dynamics. :class:`PETSConfig` holds every setting of a run.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, GymWrapper, default_info_dict_reader
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from torchrl_mbrl._common.config import Config, option, spawn_seeds
from torchrl_mbrl._common.nonfinite import check_transition
from torchrl_mbrl._common.serialization import CheckpointError, load_checkpoint, save_checkpoint
from torchrl_mbrl.diagnostics.lenses import (
    decision_metrics,
    model_lens_metrics,
    off_support_fraction,
    open_loop_metrics,
    spread_score,
)
from torchrl_mbrl.envs import Task, get_task, make_env
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.models.config import EnsembleConfig
from torchrl_mbrl.planners import PETSPlanner, PlanEvaluation, PlannerConfig
from torchrl_mbrl.runs.run_dir import RunDirMixin, train_cli
from torchrl_mbrl.value import ValueConfig, ValueLearner, make_value_learner

__all__ = ["DEFAULT_ENV", "PETS", "PETSConfig", "cli_main"]

DEFAULT_ENV = "mbrl/CartPoleSwingUp-v0"

#: The random streams of a run, each seeded from ``spawn_seeds(seed, SEED_STREAMS)`` (new
#: streams are appended, so the others keep their seeds). ``"lenses"`` is the lens
#: diagnostics' own stream: computing them draws nothing from the run's streams; ``"value"``
#: is the learned terminal value's (:mod:`torchrl_mbrl.value`).
SEED_STREAMS = ("env", "model", "model_env", "planner", "random_actions", "lenses", "value")


@dataclasses.dataclass
class PETSConfig(Config):
    """Every setting of a PETS run: the planner, the ensemble and the loop.

    The defaults are the PETS paper's reference setting (7 x 4 x 200 ensemble with 5 elites;
    horizon 15, 5 CEM iterations, 350 candidates, top 35, 20 particles, TS∞), declared once
    in :class:`~torchrl_mbrl.planners.PlannerConfig` and
    :class:`~torchrl_mbrl.models.EnsembleConfig`. :attr:`presets` holds, per env id, settings
    that learn the task in minutes on 2 CPU cores; ``PETS(env_id)`` and ``mbrl train pets
    --env env_id`` both start from :meth:`for_env` (the preset when there is one). Every
    field is a flag of ``mbrl train pets`` (``--horizon``, ``--top-candidates``,
    ``--ensemble-size``, ``--elites``, ``--episodes``, ...).

    Examples:
        >>> cfg = PETSConfig.for_env("Pendulum-v1")
        >>> cfg.planner.planning_horizon, cfg.model.hidden_sizes, cfg.episodes
        (25, (200, 200), 10)
        >>> PETSConfig().planner.num_candidates  # no preset: the paper's setting
        350
        >>> cfg.replace(top_k=5, episodes=3).flat()["top_k"]
        5
    """

    planner: PlannerConfig = option(default_factory=PlannerConfig, help="planner")
    model: EnsembleConfig = option(default_factory=EnsembleConfig, help="ensemble")
    value: ValueConfig = option(
        default_factory=ValueConfig, help="learned terminal value (an extension; off by default)"
    )
    episodes: int = option(
        10, help="planned episodes of a run (after the random ones): learn()'s budget"
    )
    initial_episodes: int = option(1, help="random-action episodes before the first fit")
    initial_steps: int = option(
        0, help="keep running random episodes until there are this many transitions"
    )
    retrain_every: int = option(1, help="planned episodes between retrains")
    retrain_every_steps: int | None = option(
        None, help="also retrain every that many transitions, mid-episode included"
    )
    max_episode_steps: int | None = option(
        None, help="cap on episode length (None: the env's time limit)"
    )
    checkpoint_every: int = option(
        1, help="with a run directory, checkpoint every that many episodes (0: only at the "
                "end of learn)",
    )
    on_nonfinite: Literal["raise", "drop"] = option(
        "raise", help="a real transition with NaN/inf: stop with an error, or drop it"
    )
    progress: bool = option(True, help="show a progress bar over env steps")
    lenses: bool = option(
        True, help="log the three lenses (fidelity/*, uncertainty/*, decision/* keys) for every "
                   "planned episode; they draw from their own random stream, so the run is the "
                   "same with or without them",
    )

    algo: ClassVar[str] = "pets"
    # Settings that learn each task in a few minutes on 2 CPU cores, each with the
    # measurement behind it.
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "mbrl/CartPoleSwingUp-v0": dict(
            # 3 hidden layers, not 2: measured (2026-12-14, 1 thread, shared 2-core EPYC)
            # success within 10 planned episodes on seeds 0/1/2 (first at episodes 9/9/8;
            # ~100-107 s CPU per run), vs seed 0 without success (return 26.1 at episode 10)
            # with (200, 200). A 4x planning budget (200 candidates, 10 particles) with
            # (200, 200) was no better on seed 0 (10.8 at episode 5) and ~1.7x the CPU time.
            num_members=5, num_elites=5, hidden_sizes=(200, 200, 200), planning_horizon=15,
            optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
            # with a few hundred rows the default early stopping (20 % holdout, patience 10)
            # stops while the model still improves near upright; measured on seed 0:
            # returns 26.1 vs 10.7 at episode 10
            holdout_ratio=0.1, patience=25, max_epochs=600,
        ),
        "Pendulum-v1": dict(
            # horizon 25, not 15: measured (2026-12-14, 1 thread) mean return over episodes
            # 6-10 of -188.6 / -119.6 / -193.2 on seeds 0/1/2 vs -197.8 / -123.2 / -200.6
            # at 15 (the swing-ups from near the bottom gain most); 1.7x the model rows per
            # action
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=25,
            optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
        ),
        "InvertedPendulum-v5": dict(
            # measured (examples/benchmarks/results/pets_returns.md, 2026-12-14, seed 0):
            # planned returns 79, 61, 74, 69, 66 -- far above random (~5), short of 1000 (a
            # planning limit of the constant alive reward, see there); 100 random steps
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=15,
            optim_steps=3, num_candidates=100, top_k=10, num_particles=5, episodes=5,
            initial_steps=100,
        ),
        "Reacher-v5": dict(
            # the setting of examples/pets_reacher.py before issue 12 (50-step episodes, two
            # random ones); no recorded measurement of its returns yet
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=10,
            optim_steps=4, num_candidates=150, top_k=15, num_particles=5, initial_episodes=2,
            episodes=8,
        ),
        "FetchReachDense-v4": dict(
            # the setting of examples/pets_fetch_reach.py before issue 12 (50-step episodes,
            # two random ones); no recorded measurement of its returns yet
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=10,
            optim_steps=3, num_candidates=100, top_k=10, num_particles=4, initial_episodes=2,
            episodes=5,
        ),
    }

    def __post_init__(self) -> None:
        if self.initial_episodes < 1:
            raise ValueError("initial_episodes must be >= 1 (the model needs data to fit).")
        if self.retrain_every < 1:
            raise ValueError(f"retrain_every must be >= 1 episode, got {self.retrain_every}.")
        if self.retrain_every_steps is not None and self.retrain_every_steps < 1:
            raise ValueError(
                f"retrain_every_steps must be >= 1 (or None), got {self.retrain_every_steps}."
            )
        if self.checkpoint_every < 0:
            raise ValueError(
                f"checkpoint_every must be >= 0 (0: never), got {self.checkpoint_every}."
            )
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}.")
        if self.on_nonfinite not in ("raise", "drop"):
            raise ValueError(
                f"on_nonfinite must be 'raise' or 'drop', got {self.on_nonfinite!r}."
            )


def _env_id_of(env: Any) -> str | None:
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return spec.id
    inner = getattr(env, "_env", None)  # torchrl GymWrapper keeps the gym env here
    if inner is not None and getattr(inner, "spec", None) is not None:
        return inner.spec.id
    return None


def _bounds(env: EnvBase) -> tuple[torch.Tensor, torch.Tensor]:
    spec = env.action_spec
    space = getattr(spec, "space", None)
    low = getattr(space, "low", None)
    if low is None:
        raise ValueError(
            "PETS needs a bounded continuous action space (gymnasium Box with finite bounds); "
            f"got {spec}."
        )
    low, high = space.low.reshape(-1).float(), space.high.reshape(-1).float()
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        raise ValueError(f"PETS needs finite action bounds, got low={low}, high={high}.")
    return low, high


class _SuccessReader(default_info_dict_reader):
    """Reads ``info["is_success"]`` (a Python or numpy bool) into the tensordict."""

    def __init__(self) -> None:
        super().__init__(["is_success"], spec=[Categorical(2, shape=(), dtype=torch.bool)])

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        if "is_success" in info_dict:
            info_dict = {**info_dict, "is_success": np.asarray(bool(info_dict["is_success"]))}
        return super().__call__(info_dict, tensordict)


def _planned_inputs(evaluation: PlanEvaluation) -> tuple[torch.Tensor, torch.Tensor]:
    """The chosen plans' imagined model inputs: particle states ``t = 1 .. H-1`` with the
    plan's action there, live particles only (``([M, o], [M, a])`` on the CPU)."""
    states = evaluation.states[:, :, 1:-1]  # [B, P, H-1, o]
    b, p, h1 = states.shape[:3]
    actions = evaluation.actions[:, None, 1:].expand(b, p, h1, -1)  # [B, P, H-1, a]
    live = ~evaluation.done[:, :, :-1]  # alive at t = 1 .. H-1
    return states[live].cpu(), actions[live].cpu()


@torch.no_grad()
def _epistemic_spread(model: DynamicsModel, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """`[N]` the model's epistemic spread (standardised,
    :func:`~torchrl_mbrl.diagnostics.lenses.spread_score`)
    at ``obs`` `[N, o]`, ``act`` `[N, a]`; ``inf`` where a state or the prediction is not
    finite (a diverged imagined state is off the support by any measure)."""
    spread = torch.full((obs.shape[0],), math.inf)
    finite = torch.isfinite(obs).all(-1) & torch.isfinite(act).all(-1)
    if bool(finite.any()):
        dev = model.input_mean.device
        pred = model.predict(obs[finite].to(dev, torch.float32), act[finite].to(dev, torch.float32),
                             allow_nonfinite=True)
        s = spread_score(pred.epistemic_var, model.target_std[..., : model.obs_dim]).cpu()
        spread[finite] = torch.where(torch.isfinite(s), s, math.inf)
    return spread


class PETS(RunDirMixin):
    """Probabilistic ensembles with trajectory sampling on a real environment.

    The loop: ``initial_episodes`` episodes with uniformly random actions, fit the
    :class:`~torchrl_mbrl.models.DynamicsModel` on all transitions, then each episode plans
    every action with :class:`~torchrl_mbrl.planners.PETSPlanner` in a
    :class:`~torchrl_mbrl.envs.ModelEnv`, executes it, stores the transition and retrains on
    the cadence ``retrain_every`` (episodes) / ``retrain_every_steps`` (transitions). Each
    retrain warm-starts from the current weights and optimiser state and logs holdout NLL
    and calibration.

    Args:
        env (str or gymnasium.Env or torchrl EnvBase): an env id (built with
            :func:`~torchrl_mbrl.envs.make_env`), a gymnasium env (wrapped in ``GymWrapper``)
            or a torchrl env over a gymnasium env (one episode at a time, batch size ``()``).
        config (PETSConfig or dict, optional): the run's settings; default
            ``PETSConfig.for_env(env_id)`` (the env's preset when it has one, else the PETS
            paper's setting).

    Keyword Args:
        seed (int, optional): the run's seed; the env, the model (weights and trainer), the
            model env, the planner and the random actions each get their own stream
            (``spawn_seeds(seed, SEED_STREAMS)``). ``None``: seeded from the OS.
        device: where the model and planner live (CPU default).
        out_dir (str or Path, optional): run directory: ``config.json`` (the config's dict),
            ``progress.csv``/``.json``, ``learning_curve.png``, ``summary.json`` and the
            checkpoint ``agent.pt``, written atomically after every ``checkpoint_every``
            episodes (random ones included). Its writability is checked before every episode.
        task (Task, optional): the reward/termination; default ``get_task(env_id)``.
        value_function (callable or TensorDictModule, optional): **an extension**: a given
            (not learned) terminal value ``[*, o] -> [*]`` for the planner, added as
            ``value_discount**H * V(s_H)`` with the rewards discounted by ``value_discount``
            (e.g. :class:`sb3_mbrl.SACStateValue` of an agent trained by MBPO, with the
            agent's ``gamma``); it is not saved with the agent (pass it again to ``load``).
            For a value learned while PETS collects, set ``terminal_value="sac"`` or ``"td"``
            instead (:mod:`torchrl_mbrl.value`).
        **overrides: flat :class:`PETSConfig` field names applied over ``config``
            (``top_k=10``, ``num_members=3``, ``episodes=5``, ...); an unknown name raises a
            ``TypeError`` naming the closest option.

    Attributes:
        config (PETSConfig): the resolved settings. history (list of dict): one row per
            finished episode (``episode``, ``return``, ``env_steps``, ``wall_time_s``,
            ``cpu_time_s``, ...). model (DynamicsModel), model_env (ModelEnv), planner
            (PETSPlanner), env (EnvBase), task (Task), seed, env_id, device.

    Examples:
        >>> agent = PETS("Pendulum-v1", seed=0, num_members=3, hidden_sizes=(32,),
        ...              planning_horizon=5, optim_steps=2, num_candidates=20, top_k=4,
        ...              num_particles=2, max_episode_steps=20, progress=False, max_epochs=5)
        >>> rows = agent.learn(1).history  # one random episode, then one planned
        >>> [(r["episode"], r["random"]) for r in rows], "holdout_nll" in rows[1]
        ([(0, True), (1, False)], True)
        >>> agent.config.planner.top_k, agent.budget_done
        (4, 1)
    """

    algo_name: ClassVar[str] = "pets"
    checkpoint_name: ClassVar[str] = "agent.pt"
    budget_unit: ClassVar[str] = "episodes"

    def __init__(
        self,
        env: str | gym.Env | EnvBase,
        config: PETSConfig | Mapping[str, Any] | None = None,
        *,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        task: Task | None = None,
        value_function: Callable[[torch.Tensor], torch.Tensor] | TensorDictModuleBase | None = None,
        **overrides: Any,
    ) -> None:
        if isinstance(config, (int, np.integer)) and not isinstance(config, bool):
            raise TypeError(
                "PETS(env, seed) is gone: seed is keyword-only now, PETS(env, seed=...); the "
                "second positional argument is the PETSConfig."
            )
        self.env_id = env if isinstance(env, str) else _env_id_of(env)
        if config is None:
            config = PETSConfig.for_env(self.env_id)
        elif isinstance(config, Mapping):
            config = PETSConfig.from_dict(config)
        elif not isinstance(config, PETSConfig):
            raise TypeError(f"config must be a PETSConfig or a dict, got {type(config).__name__}.")
        self.config: PETSConfig = config.replace(**overrides)
        cfg = self.config
        self.seed = None if seed is None else int(seed)
        self.device = torch.device(device)
        seeds = spawn_seeds(self.seed, SEED_STREAMS)
        if isinstance(env, str):
            env = GymWrapper(make_env(env, seed=seeds["env"]), device="cpu")
        elif isinstance(env, gym.Env):
            env = GymWrapper(env, device="cpu")
            if seeds["env"] is not None:
                env.set_seed(seeds["env"])
        elif not isinstance(env, EnvBase):
            raise TypeError(
                "env must be an env id, a gymnasium.Env or a torchrl EnvBase; got "
                f"{type(env).__name__}."
            )
        if tuple(env.batch_size) != ():
            raise ValueError(
                f"PETS runs one episode at a time; got an env with batch size {env.batch_size}."
            )
        self.env = env
        if task is None:
            if self.env_id is None:
                raise ValueError("cannot infer the env id; pass task=torchrl_mbrl.envs.Task(...).")
            task = get_task(self.env_id)
        self.task = task
        self.action_low, self.action_high = _bounds(env)
        if self.action_low.numel() != task.action_dim:
            raise ValueError(
                f"task {task.env_id} has action_dim {task.action_dim}, the env "
                f"{self.action_low.numel()}."
            )
        self._has_success = False
        self._maybe_read_success()
        self.max_episode_steps = cfg.max_episode_steps or self._env_time_limit() or 1000
        self.model = DynamicsModel(
            task.obs_dim, task.action_dim, task=task, device=self.device, seed=seeds["model"],
            **cfg.model.model_kwargs(),
        )
        planner_kwargs = cfg.planner.planner_kwargs()
        self.model_env = ModelEnv(
            self.model, task, action_low=self.action_low, action_high=self.action_high,
            propagation=cfg.planner.propagation, device=self.device, seed=seeds["model_env"],
        )
        self.value: ValueLearner | None = make_value_learner(
            cfg.value, task, self.action_low, self.action_high, device=self.device,
            seed=seeds["value"],
        )
        if value_function is not None and self.value is not None:
            raise ValueError(
                f"PETS got both value_function= and terminal_value={cfg.value.terminal_value!r} "
                "(a learned value); pass one of them."
            )
        if self.value is not None and cfg.value.value_branches:
            self.value.set_dynamics(self._value_dynamics)
        terminal = self.value if self.value is not None else value_function
        if terminal is not None:
            planner_kwargs.update(terminal_value=terminal, discount=cfg.value.value_discount)
        self.value_function = value_function
        self.planner = PETSPlanner(self.model_env, seed=seeds["planner"], **planner_kwargs)
        self._rng = np.random.default_rng(seeds["random_actions"])
        self._lens_gen = torch.Generator(device=self.device)
        if seeds["lenses"] is None:
            self._lens_gen.seed()
        else:
            self._lens_gen.manual_seed(seeds["lenses"])
        self._obs: list[torch.Tensor] = []
        self._act: list[torch.Tensor] = []
        self._next_obs: list[torch.Tensor] = []
        self.env_steps = 0
        self.episodes_done = 0
        self._planned_episodes = 0
        self._steps_since_fit = 0
        self.fitted = False
        self._cpu_offset = 0.0  # CPU seconds of the run before this process (resume)
        self._cpu_start = time.process_time()
        self._wall_offset = 0.0  # wall seconds of the run before this process (resume)
        self._wall_start = time.perf_counter()
        self.last_fit: dict[str, Any] = {}
        self._open_run_dir(out_dir, cfg.to_dict(), title=f"PETS on {self.env_id}")

    def _value_dynamics(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """The learned value's model branches: next observations `[N, o]` of ``obs [N, o]``
        under env-unit ``action [N, a]``, one elite member per row (TS1), drawn from the value's
        own generator; non-finite rows are returned (the learner cuts them)."""
        if not self.fitted:
            raise RuntimeError("the value's model branches need a fitted model.")
        assert self.value is not None
        nxt, _, _ = self.model.sample(obs, action, propagation="ts1",
                                      generator=self.value.generator, allow_nonfinite=True)
        return nxt

    # -- configuration ------------------------------------------------------------------------
    @property
    def on_nonfinite(self) -> str:
        """``config.on_nonfinite``: ``"raise"`` or ``"drop"`` a real transition with NaN/inf."""
        return self.config.on_nonfinite

    @property
    def budget_done(self) -> int:
        """Planned episodes run so far (what ``learn(n)`` and ``episodes`` count)."""
        return self._planned_episodes

    def _env_time_limit(self) -> int | None:
        inner = getattr(self.env, "_env", None)
        while inner is not None:
            if isinstance(inner, gym.wrappers.TimeLimit):
                return int(inner._max_episode_steps)
            inner = getattr(inner, "env", None)
        return self.task.max_episode_steps

    def _maybe_read_success(self) -> None:
        # Envs that report info["is_success"] (Fetch, the swing-up) get a "success" column.
        inner = getattr(self.env, "_env", None)
        if inner is None or not hasattr(self.env, "set_info_dict_reader"):
            return
        try:
            _, info = inner.reset()
            if isinstance(info, dict) and "is_success" not in info:
                # Fetch envs report it only after a step; every episode starts with a reset.
                _, _, _, _, info = inner.step(inner.action_space.sample())
        except Exception:  # pragma: no cover - env without a plain reset/step
            return
        if isinstance(info, dict) and "is_success" in info:
            self.env.set_info_dict_reader(_SuccessReader())
            self._has_success = True

    # -- data and model -----------------------------------------------------------------------
    def dataset(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """All real transitions so far: ``(obs [N, o], action [N, a], next_obs [N, o])``."""
        if not self._obs:
            o, a = self.task.obs_dim, self.task.action_dim
            return torch.zeros(0, o), torch.zeros(0, a), torch.zeros(0, o)
        return torch.stack(self._obs), torch.stack(self._act), torch.stack(self._next_obs)

    def fit_model(self) -> dict[str, Any]:
        """Fit the ensemble on all data; returns the report's scalars (holdout NLL, ...)."""
        obs, act, next_obs = self.dataset()
        start = time.perf_counter()
        report = self.model.fit(obs, act, next_obs)
        self.fitted = True
        self._steps_since_fit = 0
        self.last_fit = {k: v for k, v in report.as_dict().items()}
        self.last_fit["fit_time_s"] = time.perf_counter() - start
        self.last_fit["elites"] = list(report.elites)
        return self.last_fit

    def _random_action(self) -> torch.Tensor:
        u = self._rng.uniform(size=self.action_low.shape)
        return self.action_low + torch.as_tensor(u, dtype=torch.float32) * (
            self.action_high - self.action_low
        )

    def predict(self, observation: Any) -> np.ndarray:
        """The planner's action for one real observation ``[o]`` (numpy in, numpy out)."""
        obs = torch.as_tensor(np.asarray(observation), dtype=torch.float32)
        td = TensorDict({"observation": obs}, [])
        return self.planner(td)["action"].cpu().numpy()

    # -- the three lenses ---------------------------------------------------------------------
    @torch.no_grad()
    def _evaluate_plans(self, plans: Sequence[tuple[torch.Tensor, torch.Tensor]]
                        ) -> PlanEvaluation:
        """The chosen plans of ``T`` steps (``(obs [o], plan [1, H, A])`` each) rolled out in
        one batch by the planner's particles, on the lenses' own random stream."""
        obs = torch.stack([o for o, _ in plans])
        return self.planner.evaluate_plan(
            obs, torch.cat([p for _, p in plans]), generator=self._lens_gen
        )

    def _episode_lenses(
        self,
        episode_start: int,
        evaluated: Sequence[PlanEvaluation],
        rewards: Sequence[float],
    ) -> dict[str, float]:
        """The lens keys of the planned episode that just ended, before any refit.

        - fidelity/uncertainty: :func:`~torchrl_mbrl.diagnostics.lenses.model_lens_metrics` of the
          current model on the transitions stored since its last fit (the fresh data);
        - open-loop RMSE along the episode's executed trajectory under its actions (when its
          stored transitions are contiguous, i.e. none was dropped);
        - decision: the predicted first-step rewards summed over the episode vs its return,
          and the share of the chosen plans' imagined states (with the plans' actions there)
          whose epistemic spread exceeds the 95th percentile of the spread on the model's
          training rows;
        - not a lens key: ``plan_return_predicted`` / ``plan_return_realised`` /
          ``plan_return_gap``, the chosen plans' whole-horizon predicted return vs the real
          return of the ``H`` steps that followed, averaged over the steps with ``H`` steps
          left in the episode (how much the planner over-promised over its horizon).
        """
        model = self.model
        obs, act, nxt = self.dataset()
        n = obs.shape[0]
        n_fit = n - self._steps_since_fit  # the rows the model was last fit on
        out = model_lens_metrics(model, obs[n_fit:], act[n_fit:], nxt[n_fit:])
        ep_obs, ep_act, ep_nxt = obs[episode_start:], act[episode_start:], nxt[episode_start:]
        if ep_obs.shape[0] > 0 and torch.equal(ep_obs[1:], ep_nxt[:-1]):
            trajectory = torch.cat([ep_obs, ep_nxt[-1:]])
            out.update(open_loop_metrics(model, trajectory, ep_act, generator=self._lens_gen))
        off_support = math.nan
        planned = [_planned_inputs(e) for e in evaluated]
        if planned and n_fit > 0:
            query = _epistemic_spread(model, torch.cat([o for o, _ in planned]),
                                      torch.cat([a for _, a in planned]))
            reference = _epistemic_spread(model, obs[:n_fit], act[:n_fit])
            off_support = off_support_fraction(query, reference[torch.isfinite(reference)])
        predicted = sum(float(e.first_reward.sum()) for e in evaluated)
        out.update(decision_metrics(predicted, float(sum(rewards)), off_support=off_support))
        h = self.planner.planning_horizon
        windows = len(rewards) - h + 1
        if evaluated and windows > 0:
            plan_pred = torch.cat([e.predicted_return for e in evaluated])[:windows].double()
            real = torch.as_tensor(rewards, dtype=torch.float64).unfold(0, h, 1).sum(-1)
            out["plan_return_predicted"] = float(plan_pred.mean())
            out["plan_return_realised"] = float(real.mean())
            out["plan_return_gap"] = float((plan_pred - real).mean())
        return out

    # -- the loop -----------------------------------------------------------------------------
    def run_episode(self, random: bool = False, bar: Any = None) -> dict[str, Any]:
        """Run one real episode (random actions or planned), store its transitions."""
        if self.logger is not None:
            self.logger.check()  # a dead run dir stops the run here, not at the final save
        td: TensorDictBase = self.env.reset()
        self.planner.reset()
        ep_return, length, plan_time, rows_before = 0.0, 0, 0.0, self.planner.total_model_rows
        success = None
        action_spec = self.env.action_spec
        fits_mid_episode = []
        dropped = 0
        env_id = str(self.env_id)
        lens = self.config.lenses and not random
        episode_start = len(self._obs)
        lens_time, plan = 0.0, None
        # per stored planned step: its start state and chosen plan, evaluated in one batch
        # at the episode's end (or before a mid-episode refit) by the model that planned it
        plans: list[tuple[torch.Tensor, torch.Tensor]] = []
        evaluated: list[PlanEvaluation] = []
        rewards: list[float] = []  # the stored steps' real rewards
        value = self.value
        value_time = 0.0
        terminal: list[tuple[float, float]] = []  # per planned step: V's mean and score share
        # The reset observation has no transition to drop: it always raises.
        check_transition(env_id=env_id, step=self.env_steps, obs=td.get("observation"))
        for _ in range(self.max_episode_steps):
            if random:
                td.set("action", self._random_action().to(action_spec.dtype))
            else:
                if value is not None and value.owed_updates:
                    # the steps owed for the transitions so far (all of the random episodes'
                    # before the first planned action), then value_utd per stored step
                    start = time.perf_counter()
                    value.update()
                    value_time += time.perf_counter() - start
                start = time.perf_counter()
                td = self.planner(td)
                plan_time += time.perf_counter() - start
                if "terminal_value" in self.planner.last_info:
                    info = self.planner.last_info
                    terminal.append((info["terminal_value"], info["terminal_share"]))
                if lens:
                    plan = self.planner.last_plan
            act = td.get("action").reshape(-1).float()
            # Checked before the real env acts on it.
            if not check_transition(env_id=env_id, step=self.env_steps,
                                    on_nonfinite=self.on_nonfinite, action=act):
                dropped += 1
                break
            td = self.env.step(td)
            obs = td.get("observation").reshape(-1).float()
            nxt = td.get(("next", "observation")).reshape(-1).float()
            reward = td.get(("next", "reward"))
            self.env_steps += 1
            if not check_transition(env_id=env_id, step=self.env_steps - 1,
                                    on_nonfinite=self.on_nonfinite, next_obs=nxt, reward=reward):
                dropped += 1
                if bar is not None:
                    bar.update(1)
                if not torch.isfinite(nxt).all() or bool(td.get(("next", "done")).any()):
                    break  # no state to plan from
                td = step_mdp(td)
                continue
            self._obs.append(obs)
            self._act.append(act)
            self._next_obs.append(nxt)
            if value is not None:
                value.add(obs, act, nxt)
            if plan is not None:
                plans.append((obs, plan))
            ep_return += float(reward.sum())
            rewards.append(float(reward.sum()))
            length += 1
            self._steps_since_fit += 1
            if self._has_success and ("next", "is_success") in td.keys(True):
                success = bool(td.get(("next", "is_success")).any())
            if bar is not None:
                bar.update(1)
            if (
                not random
                and self.config.retrain_every_steps is not None
                and self._steps_since_fit >= self.config.retrain_every_steps
            ):
                if plans:
                    start = time.perf_counter()
                    evaluated.append(self._evaluate_plans(plans))
                    plans = []
                    lens_time += time.perf_counter() - start
                fits_mid_episode.append(self.fit_model())
            if bool(td.get(("next", "done")).any()):
                break
            td = step_mdp(td)
        row: dict[str, Any] = {
            "episode": self.episodes_done,
            "return": ep_return,
            "env_steps": self.env_steps,
            "length": length,
            "random": random,
        }
        if self._has_success:
            row["success"] = success
        if not random:
            row["plan_ms"] = 1000.0 * plan_time / max(length, 1)
            row["model_rows_per_step"] = (self.planner.total_model_rows - rows_before) / max(
                length, 1
            )
        row["mid_episode_fits"] = len(fits_mid_episode)
        if value is not None:
            row.update(value.pop_stats())
            row["value/time_s"] = value_time
        if terminal:
            # the planner's mean discounted terminal value over its particles, and the share of
            # the plan score's magnitude that came from it, averaged over the episode's actions
            row["value/terminal_value"] = float(np.mean([v for v, _ in terminal]))
            row["value/terminal_share"] = float(np.mean([sh for _, sh in terminal]))
        if self.on_nonfinite == "drop":
            row["nonfinite_dropped"] = dropped
        if lens and length > 0:
            start = time.perf_counter()
            if plans:
                evaluated.append(self._evaluate_plans(plans))
            row.update(self._episode_lenses(episode_start, evaluated, rewards))
            row["lens_time_s"] = lens_time + time.perf_counter() - start
        self.episodes_done += 1
        if not random:
            self._planned_episodes += 1
        return row

    @property
    def in_random_phase(self) -> bool:
        """Whether the next episode is a random-action one (before the first fit)."""
        return (
            self.episodes_done < self.config.initial_episodes
            or self.env_steps < self.config.initial_steps
        ) and not self.fitted

    def learn(self, num_episodes: int | None = None) -> PETS:
        """Run ``num_episodes`` planned episodes (default: what is left of
        ``config.episodes``); returns ``self``, the rows are in :attr:`history`.

        A fresh agent first runs random-action episodes (``initial_episodes``, more while it
        has fewer than ``initial_steps`` transitions), fits the model, then plans; the random
        episodes are rows too (``random=True``) and do not count against ``num_episodes``.

        Each row has ``episode``, ``return``, ``env_steps`` (cumulative), ``length``,
        ``random``, ``success`` (when the env reports ``info["is_success"]``), ``plan_ms``
        (mean planning time per action), ``model_rows_per_step`` (particle-steps through the
        model per action) and, when the model was refit after the episode, the fit's
        ``holdout_nll``, ``holdout_mse``, ``train_nll``, ``calibration_error``,
        ``coverage_50``/``coverage_90`` (standardised target units), ``epochs`` and
        ``fit_time_s``; ``cpu_time_s`` is the process CPU time of the run so far (all
        threads; a resumed run continues the count) and ``wall_time_s`` its wall time.
        """
        if num_episodes is None:
            num_episodes = self.config.episodes - self.budget_done
            if num_episodes <= 0:
                return self
        elif num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {num_episodes}.")
        every = self.config.checkpoint_every
        bar = None
        if self.config.progress:
            bar = tqdm(
                total=num_episodes * self.max_episode_steps, desc="PETS env steps",
                unit="step", dynamic_ncols=True,
            )
        try:
            planned = 0
            saved = True
            while planned < num_episodes:
                random = self.in_random_phase
                row = self.run_episode(random=random, bar=None if random else bar)
                if random:
                    refit = not self.in_random_phase
                else:
                    planned += 1
                    refit = self._planned_episodes % self.config.retrain_every == 0
                if refit and self._steps_since_fit > 0:
                    fit = self.fit_model()
                    row.update(fit)
                    row.pop("elites", None)
                    if not random and self.config.lenses and fit.get("num_holdout", 0) > 0:
                        # the refit model's one-step scores on the fit's held-out real rows
                        row["fidelity/holdout_nll"] = fit["holdout_nll"]
                        row["fidelity/holdout_mse"] = fit["holdout_mse"]
                # process CPU seconds (all threads): comparable across runs when the machine
                # is shared, unlike wall time
                row["cpu_time_s"] = self._cpu_offset + time.process_time() - self._cpu_start
                row["wall_time_s"] = round(
                    self._wall_offset + time.perf_counter() - self._wall_start, 3
                )
                self._log_row(row)
                saved = bool(every) and self.episodes_done % every == 0
                if saved:
                    self.write_checkpoint()
                if bar is not None:
                    bar.set_postfix(ep=row["episode"], ret=f"{row['return']:.1f}")
            if not saved:
                self.write_checkpoint()
        finally:
            if bar is not None:
                bar.close()
        return self

    # -- persistence --------------------------------------------------------------------------
    def _gym_env(self) -> gym.Env | None:
        inner = getattr(self.env, "_env", None)  # torchrl's GymWrapper keeps it here
        return inner if isinstance(inner, gym.Env) else None

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save everything a resumed run needs to be the same run: the config, the model
        (weights, normalisers, elites, the trainer's Adam state), the learned terminal value's
        networks, optimisers and generator (with ``terminal_value`` on), every random stream (the
        model's, the trainer's, the model env's, the planner's, the random actions' and the
        gym env's ``np_random`` and action-space RNGs), the planner's warm start (so a loaded
        agent plans the same next action), the data, the counters and the rows.

        The file holds only tensors and plain containers, written atomically (a failing write
        leaves the previous file intact) with
        :func:`torchrl_mbrl._common.serialization.save_checkpoint`. Torch's
        global RNG is not saved: nothing in the loop draws from it. A torchrl env that wraps
        no gymnasium env keeps its own RNG (not saved).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        obs, act, next_obs = self.dataset()
        model = self.model
        gym_env = self._gym_env()
        env_rng = None
        if gym_env is not None:
            env_rng = {
                "np_random": gym_env.unwrapped.np_random.bit_generator.state,
                "action_space": gym_env.action_space.np_random.bit_generator.state,
            }
        state = {
            "config": self.config.to_dict(),
            "env_id": self.env_id,
            "seed": self.seed,
            "model": {
                "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "optimizer": model.trainer.optimizer.state_dict(),
                "trainer_rng": model.trainer.generator.get_state(),
            },
            "device_rngs": {
                "device": self.device.type,
                "model": model.generator.get_state(),
                "model_env": self.model_env.generator.get_state(),
            },
            "planner": self.planner.warm_start_state(),
            "lenses_rng": self._lens_gen.get_state(),
            "value": None if self.value is None else self.value.checkpoint_state(),
            "random_actions_rng": self._rng.bit_generator.state,
            "env_rng": env_rng,
            "data": {"obs": obs, "action": act, "next_obs": next_obs},
            "rows": self.history,
            "counters": {
                "episodes_done": self.episodes_done,
                "planned_episodes": self._planned_episodes,
                "env_steps": self.env_steps,
                "steps_since_fit": self._steps_since_fit,
                "fitted": self.fitted,
                "cpu_time_s": self._cpu_offset + time.process_time() - self._cpu_start,
            },
        }
        return save_checkpoint(state, path, kind="pets")

    def _restore(self, state: Mapping[str, Any]) -> None:
        m = state["model"]
        self.model.load_state_dict(m["state_dict"])
        self.model.trainer.optimizer.load_state_dict(m["optimizer"])
        self.model.trainer.generator.set_state(m["trainer_rng"])
        rngs = state["device_rngs"]
        if rngs["device"] == self.device.type:
            self.model.generator.set_state(rngs["model"])
            self.model_env.generator.set_state(rngs["model_env"])
            self.planner.load_warm_start_state(state["planner"])
            if state.get("lenses_rng") is not None:  # absent in checkpoints before the lenses
                self._lens_gen.set_state(state["lenses_rng"])
        else:
            self.planner.total_model_rows = int(state["planner"]["total_model_rows"])
            warnings.warn(
                f"the checkpoint's model/planner generators are {rngs['device']} generators; "
                f"on {self.device.type} they restart from the seed (the run continues, but "
                "not as the same random stream).", RuntimeWarning, stacklevel=3,
            )
        self._rng.bit_generator.state = state["random_actions_rng"]
        gym_env = self._gym_env()
        if state.get("env_rng") is not None and gym_env is not None:
            gym_env.unwrapped.np_random.bit_generator.state = state["env_rng"]["np_random"]
            gym_env.action_space.np_random.bit_generator.state = state["env_rng"]["action_space"]
        data = state["data"]
        self._obs = list(data["obs"])
        self._act = list(data["action"])
        self._next_obs = list(data["next_obs"])
        if self.value is not None:
            if state.get("value") is None:
                raise CheckpointError(
                    f"the checkpoint has no learned value, but the config asks for "
                    f"terminal_value={self.config.value.terminal_value!r}."
                )
            if data["obs"].shape[0]:
                self.value.add(data["obs"], data["action"], data["next_obs"], owe=False)
            self.value.load_checkpoint_state(state["value"])
        c = state["counters"]
        self.episodes_done = int(c["episodes_done"])
        self._planned_episodes = int(c["planned_episodes"])
        self.env_steps = int(c["env_steps"])
        self._steps_since_fit = int(c["steps_since_fit"])
        self.fitted = bool(c["fitted"])
        self._cpu_offset = float(c["cpu_time_s"])
        self._cpu_start = time.process_time()
        self.history = [dict(r) for r in state["rows"]]
        last_wall = self.history[-1].get("wall_time_s") if self.history else None
        self._wall_offset = float(last_wall) if isinstance(last_wall, (int, float)) else 0.0
        self._wall_start = time.perf_counter()

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: str | gym.Env | EnvBase | None = None,
        *,
        device: torch.device | str | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        task: Task | None = None,
        value_function: Callable[[torch.Tensor], torch.Tensor] | TensorDictModuleBase | None = None,
        **overrides: Any,
    ) -> PETS:
        """Rebuild an agent from :meth:`save` or from a run directory (its ``agent.pt``).

        The agent is rebuilt from the saved config dict (:meth:`PETSConfig.from_dict`, with
        ``overrides`` applied, e.g. ``progress=False`` or a larger ``episodes``) and continues
        exactly where the checkpoint was written. Loaded from a run directory it keeps
        writing there: ``PETS.load(run_dir).learn()`` resumes a crashed run with no row lost or
        duplicated (``progress.csv`` is rewritten with the checkpoint's rows). Loaded from a
        file it has no run directory unless ``out_dir`` is given. The file is read with
        ``torch.load(..., weights_only=True)``: it cannot run code. A learned terminal value
        (``terminal_value="sac"``/``"td"``) is in the file; a given ``value_function`` is not
        and is passed again here.

        Raises:
            CheckpointError: a truncated/corrupt file, one that would need unpickling
                arbitrary objects, another algorithm's file (the message names its loader),
                or one that lacks what this version needs (naming the version that saved it).
        """
        run_dir = Path(path) if Path(path).is_dir() else None
        state = load_checkpoint(
            cls.checkpoint_file(path), kind="pets", loader="PETS.load",
            required=("config", "env_id", "model", "device_rngs", "planner", "data", "rows",
                      "counters"),
        )
        agent = cls(
            env if env is not None else state["env_id"], PETSConfig.from_dict(state["config"]),
            seed=state.get("seed"), device=device if device is not None else "cpu", task=task,
            value_function=value_function, **overrides,
        )
        agent._restore(state)
        target = out_dir if out_dir is not None else run_dir
        if target is not None:
            agent._open_run_dir(
                target, agent.config.to_dict(), title=f"PETS on {agent.env_id}",
                rows=agent.history,
            )
        return agent


# --------------------------------------------------------------------------------------------
def _print_summary(agent: PETS) -> None:
    for r in agent.history:
        extra = f" success={r['success']}" if "success" in r else ""
        nll = r.get("holdout_nll")
        nll_s = f" holdout_nll={nll:.3f}" if isinstance(nll, float) and math.isfinite(nll) else ""
        plan = f" plan={r['plan_ms']:.0f}ms/step" if "plan_ms" in r else " (random)"
        print(f"episode {r['episode']:3d}  return {r['return']:9.2f}  steps {r['env_steps']:6d}"
              f"{plan}{extra}{nll_s}")


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``mbrl train pets [options]``: run PETS and write a run directory. Returns 0.

    The flags are :class:`PETSConfig`'s fields; the settings start from
    ``PETSConfig.for_env(--env)``, as ``PETS(env_id)`` does. ``--resume RUN_DIR`` continues a
    run from its last checkpoint.
    """

    def build(args: Any, config: PETSConfig, out: Path) -> PETS:
        return PETS(args.env, config, seed=args.seed, device=args.device or "cpu", out_dir=out)

    def resume(args: Any, run_dir: Path) -> PETS:
        given = {k: getattr(args, k) for k in ("episodes", "progress")
                 if getattr(args, k, None) is not None}
        return PETS.load(run_dir, device=args.device, **given)

    return train_cli(
        argv,
        prog="mbrl train pets",
        description=(
            "Train PETS (probabilistic ensemble + trajectory sampling + CEM/MPC). Without "
            f"options: {DEFAULT_ENV} at its preset (learns in a few minutes on 2 CPU cores); "
            "an env without a preset gets the PETS paper's setting. Writes config.json, "
            "progress.csv/.json, learning_curve.png, summary.json and agent.pt to --out."
        ),
        config_cls=PETSConfig,
        default_env=DEFAULT_ENV,
        budget_field="episodes",
        build=build,
        resume=resume,
        report=_print_summary,
    )
