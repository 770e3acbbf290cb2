"""The PETS trainer: collect -> fit the ensemble -> plan each step -> retrain.

PETS (Chua et al., 2018) = a probabilistic ensemble (:class:`~torchrl_mbrl.models.DynamicsModel`)
+ trajectory sampling (:class:`~torchrl_mbrl.envs.ModelEnv`) + CEM
(:class:`~torchrl_mbrl.planners.PETSPlanner`) + receding-horizon control. The reward and
termination are the task's known functions (:func:`~torchrl_mbrl.envs.get_task`); the
ensemble learns only the dynamics. :class:`~torchrl_mbrl.pets.PETSConfig` holds every setting
of a run; :class:`~torchrl_mbrl.pets.persistence.PETSCheckpoint` saves and loads it.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import time
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, GymWrapper, TransformedEnv, default_info_dict_reader
from torchrl.envs.gym_like import GymLikeEnv
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from torchrl_mbrl._common.config import spawn_seeds
from torchrl_mbrl._common.nonfinite import check_transition
from torchrl_mbrl.envs import SeedOnFirstReset, Task, get_task, make_env
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets.config import SEED_STREAMS, PETSConfig
from torchrl_mbrl.pets.episode_lenses import episode_lenses, evaluate_plans
from torchrl_mbrl.pets.persistence import PETSCheckpoint
from torchrl_mbrl.pets.terminal_value import ValueLearner, make_value_learner
from torchrl_mbrl.planners import PETSPlanner, PlanEvaluation
from torchrl_mbrl.planners.config import native_bf16

__all__ = ["PETS"]


def _env_id_of(env: Any) -> str | None:
    spec = getattr(env, "spec", None)
    if spec is not None and getattr(spec, "id", None):
        return spec.id
    inner = getattr(env, "_env", None)  # torchrl GymWrapper keeps the gym env here
    if inner is not None and getattr(inner, "spec", None) is not None:
        return inner.spec.id
    return None


def _is_gym_like(env: EnvBase) -> bool:
    """Whether ``env`` (under any ``TransformedEnv``, whose attributes reach its base env) is
    a torchrl gym-like env, the kind that takes an info-dict reader."""
    while isinstance(env, TransformedEnv):
        env = env.base_env
    return isinstance(env, GymLikeEnv)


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


_LOG = logging.getLogger(__name__)

class _SuccessReader(default_info_dict_reader):
    """Reads ``info["is_success"]`` (a Python or numpy bool) into the tensordict; ``seen``
    turns true at the first step whose info has it (False is filled in until then)."""

    def __init__(self) -> None:
        super().__init__(["is_success"], spec=[Categorical(2, shape=(), dtype=torch.bool)])
        self.seen = False

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        if isinstance(info_dict, dict) and "is_success" in info_dict:
            self.seen = True
            info_dict = {**info_dict, "is_success": np.asarray(bool(info_dict["is_success"]))}
        return super().__call__(info_dict, tensordict)


@dataclasses.dataclass
class _Episode:
    """What one real episode gathers while it runs (:meth:`PETS.run_episode`)."""

    random: bool
    lens: bool  # score the lenses at the end (planned episodes with ``config.lenses``)
    start: int  # the episode's first row in the dataset
    model_rows_before: int  # the planner's particle-steps before the episode
    action_dtype: torch.dtype
    ep_return: float = 0.0
    rewards: list[float] = dataclasses.field(default_factory=list)  # the stored steps'
    success: bool | None = None
    dropped: int = 0
    mid_episode_fits: int = 0
    plan_time: float = 0.0
    value_time: float = 0.0
    lens_time: float = 0.0
    # per planned step: V's mean and score share
    terminal: list[tuple[float, float]] = dataclasses.field(default_factory=list)
    plan: torch.Tensor | None = None  # the last chosen plan (for the lenses)
    # per stored planned step: its start state and chosen plan, evaluated in one batch at
    # the episode's end (or before a mid-episode refit) by the model that planned it
    plans: list[tuple[torch.Tensor, torch.Tensor]] = dataclasses.field(default_factory=list)
    evaluated: list[PlanEvaluation] = dataclasses.field(default_factory=list)


class PETS(PETSCheckpoint):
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
            A directory that already holds a run is refused (resume it with :meth:`load`)
            unless ``overwrite``.
        task (Task, optional): the reward/termination; default ``get_task(env_id)``.
        value_function (callable or TensorDictModule, optional): **an extension**: a given
            (not learned) terminal value ``[*, o] -> [*]`` for the planner, added as
            ``value_discount**H * V(s_H)`` with the rewards discounted by ``value_discount``
            (e.g. :class:`sb3_mbrl.SACStateValue` of an agent trained by MBPO, with the
            agent's ``gamma``); it is not saved with the agent (pass it again to ``load``).
            For a value learned while PETS collects, set ``terminal_value="sac"`` or ``"td"``
            instead (:mod:`torchrl_mbrl.pets.terminal_value`).
        overwrite (bool): replace the run already in ``out_dir`` (its files are removed);
            default ``False``: such a directory is refused with
            :class:`~torchrl_mbrl.runs.guard.RunDirectoryExistsError`.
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
        overwrite: bool = False,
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
            # seeded at its first reset (the first episode): construction leaves it untouched
            if seeds["env"] is not None:
                env = SeedOnFirstReset(env, seeds["env"], lazy=True)
            env = GymWrapper(env, device="cpu")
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
        self._success_reader = self._read_success()
        self.max_episode_steps = cfg.max_episode_steps or self._env_time_limit() or 1000
        self.model = DynamicsModel(
            task.obs_dim, task.action_dim, task=task, device=self.device, seed=seeds["model"],
            **cfg.model.model_kwargs(),
        )
        cfg = self.config = self._resolve_precision(cfg)
        planner_kwargs = cfg.planner.planner_kwargs(self.device)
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
        self.open_run_dir(out_dir, overwrite=overwrite)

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

    def _resolve_precision(self, cfg: PETSConfig) -> PETSConfig:
        # "auto" becomes the precision chosen for this device (config.json records it); a bf16
        # request on a device without native bf16 runs, with a warning that it is emulated
        chosen = cfg.planner.resolved_precision(self.device)
        asked = cfg.planner.bf16 or cfg.planner.precision == "bf16"  # auto: native by choice
        if asked and not native_bf16(self.device):
            _LOG.warning(
                "planning in bf16 on %s, which has no native bf16 matmuls (no avx512_bf16/amx "
                "flag): emulated, far slower than fp32. Use precision='fp32' or 'auto'.",
                self.device,
            )
        if cfg.planner.precision == "auto":
            _LOG.info("precision auto: planning in %s on %s", chosen, self.device)
            cfg = cfg.replace(planner=cfg.planner.replace(precision=chosen, bf16=False))
        return cfg

    def _read_success(self) -> _SuccessReader | None:
        # Envs that report info["is_success"] (Fetch, the swing-up) get a "success" column,
        # from the first real step that reports it: the env is not stepped here.
        if getattr(self.env, "_env", None) is None or not _is_gym_like(self.env):
            return None
        reader = _SuccessReader()
        self.env.set_info_dict_reader(reader)
        return reader

    @property
    def _has_success(self) -> bool:
        return self._success_reader is not None and self._success_reader.seen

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

    # -- the loop -----------------------------------------------------------------------------
    def run_episode(self, random: bool = False, bar: Any = None) -> dict[str, Any]:
        """Run one real episode (random actions or planned), store its transitions; returns
        its row (:meth:`learn` adds the fit's keys and the run's CPU and wall time)."""
        if self.logger is not None:
            self.logger.check()  # a dead run dir stops the run here, not at the final save
        td: TensorDictBase = self.env.reset()
        self.planner.reset()
        episode = _Episode(
            random=random, lens=self.config.lenses and not random, start=len(self._obs),
            model_rows_before=self.planner.total_model_rows,
            action_dtype=self.env.action_spec.dtype,
        )
        # The reset observation has no transition to drop: it always raises.
        check_transition(env_id=str(self.env_id), step=self.env_steps, obs=td.get("observation"))
        for _ in range(self.max_episode_steps):
            td = self._choose_action(td, episode)
            action = td.get("action").reshape(-1).float()
            # Checked before the real env acts on it.
            if not check_transition(env_id=str(self.env_id), step=self.env_steps,
                                    on_nonfinite=self.on_nonfinite, action=action):
                episode.dropped += 1
                break
            td = self.env.step(td)
            self.env_steps += 1
            if self._record_step(td, action, episode, bar):
                break
            td = step_mdp(td)
        return self._finish_episode(episode)

    def _choose_action(self, td: TensorDictBase, episode: _Episode) -> TensorDictBase:
        """Set ``td["action"]``: uniform in the bounds, or the planner's (after paying the
        learned value's owed updates), noting its terminal value and its plan for the lenses."""
        if episode.random:
            td.set("action", self._random_action().to(episode.action_dtype))
            return td
        value = self.value
        if value is not None and value.owed_updates:
            # the steps owed for the transitions so far (all of the random episodes' before
            # the first planned action), then value_utd per stored step
            start = time.perf_counter()
            value.update()
            episode.value_time += time.perf_counter() - start
        start = time.perf_counter()
        td = self.planner(td)
        episode.plan_time += time.perf_counter() - start
        info = self.planner.last_info
        if "terminal_value" in info:
            episode.terminal.append((info["terminal_value"], info["terminal_share"]))
        if episode.lens:
            episode.plan = self.planner.last_plan
        return td

    def _record_step(self, td: TensorDictBase, action: torch.Tensor, episode: _Episode,
                     bar: Any) -> bool:
        """Store the real transition the env just made (or drop a non-finite one), refit
        mid-episode on the ``retrain_every_steps`` cadence; returns whether the episode is over."""
        obs = td.get("observation").reshape(-1).float()
        nxt = td.get(("next", "observation")).reshape(-1).float()
        reward = td.get(("next", "reward"))
        if not check_transition(env_id=str(self.env_id), step=self.env_steps - 1,
                                on_nonfinite=self.on_nonfinite, next_obs=nxt, reward=reward):
            episode.dropped += 1
            if bar is not None:
                bar.update(1)
            # no state to plan from
            return not torch.isfinite(nxt).all() or bool(td.get(("next", "done")).any())
        self._store_transition(obs, action, nxt)
        if episode.plan is not None:
            episode.plans.append((obs, episode.plan))
        episode.ep_return += float(reward.sum())
        episode.rewards.append(float(reward.sum()))
        self._steps_since_fit += 1
        if self._has_success and ("next", "is_success") in td.keys(True):
            episode.success = bool(td.get(("next", "is_success")).any())
        if bar is not None:
            bar.update(1)
        every = self.config.retrain_every_steps
        if not episode.random and every is not None and self._steps_since_fit >= every:
            self._evaluate_pending_plans(episode)  # by the model that planned them
            episode.mid_episode_fits += 1
            self.fit_model()
        return bool(td.get(("next", "done")).any())

    def _store_transition(self, obs: torch.Tensor, action: torch.Tensor,
                          next_obs: torch.Tensor) -> None:
        self._obs.append(obs)
        self._act.append(action)
        self._next_obs.append(next_obs)
        if self.value is not None:
            self.value.add(obs, action, next_obs)

    def _evaluate_pending_plans(self, episode: _Episode) -> None:
        """Roll out the stored steps' chosen plans in one batch on the lenses' stream
        (:func:`~torchrl_mbrl.pets.episode_lenses.evaluate_plans`), timed in ``lens_time``."""
        if not episode.plans:
            return
        start = time.perf_counter()
        episode.evaluated.append(evaluate_plans(self.planner, episode.plans, self._lens_gen))
        episode.plans = []
        episode.lens_time += time.perf_counter() - start

    def _finish_episode(self, episode: _Episode) -> dict[str, Any]:
        """The episode's row; counts the episode."""
        random, length = episode.random, len(episode.rewards)
        row: dict[str, Any] = {
            "episode": self.episodes_done,
            "return": episode.ep_return,
            "env_steps": self.env_steps,
            "length": length,
            "random": random,
        }
        if self._has_success:
            row["success"] = episode.success
        if not random:
            row["plan_ms"] = 1000.0 * episode.plan_time / max(length, 1)
            row["model_rows_per_step"] = (
                self.planner.total_model_rows - episode.model_rows_before
            ) / max(length, 1)
        row["mid_episode_fits"] = episode.mid_episode_fits
        if self.value is not None:
            row.update(self.value.pop_stats())
            row["value/time_s"] = episode.value_time
        if episode.terminal:
            # the planner's mean discounted terminal value over its particles, and the share of
            # the plan score's magnitude that came from it, averaged over the episode's actions
            row["value/terminal_value"] = float(np.mean([v for v, _ in episode.terminal]))
            row["value/terminal_share"] = float(np.mean([sh for _, sh in episode.terminal]))
        if self.on_nonfinite == "drop":
            row["nonfinite_dropped"] = episode.dropped
        if episode.lens and length > 0:
            row.update(self._episode_lenses(episode))
        self.episodes_done += 1
        if not random:
            self._planned_episodes += 1
        return row

    def _episode_lenses(self, episode: _Episode) -> dict[str, float]:
        """The lens keys of the planned episode that just ended, before any refit
        (:func:`~torchrl_mbrl.pets.episode_lenses.episode_lenses`) and ``lens_time_s``."""
        start = time.perf_counter()
        earlier = episode.lens_time
        self._evaluate_pending_plans(episode)
        out = episode_lenses(
            self.model, self.dataset(), num_fitted=len(self._obs) - self._steps_since_fit,
            episode_start=episode.start, evaluated=episode.evaluated, rewards=episode.rewards,
            planning_horizon=self.planner.planning_horizon, generator=self._lens_gen,
        )
        out["lens_time_s"] = earlier + time.perf_counter() - start
        return out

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
