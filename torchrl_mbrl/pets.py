"""The PETS loop (collect -> fit the ensemble -> plan each step -> retrain) and its CLI.

PETS (Chua et al., 2018) = a probabilistic ensemble (:class:`~torchrl_mbrl.models.DynamicsModel`)
+ trajectory sampling (:class:`~torchrl_mbrl.envs.ModelEnv`) + CEM
(:class:`~torchrl_mbrl.planners.PETSPlanner`) + receding-horizon control. The reward and
termination are the task's known functions (:func:`~torchrl_mbrl.envs.get_task`); the
ensemble learns only the dynamics.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical
from torchrl.envs import EnvBase, GymWrapper, default_info_dict_reader
from torchrl.envs.utils import step_mdp
from tqdm.auto import tqdm

from torchrl_mbrl.checks import OnNonFinite, check_transition
from torchrl_mbrl.envs import Task, get_task, make_env
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.experiment import RunLogger
from torchrl_mbrl.io import atomic_write, load_checkpoint, save_checkpoint
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner

__all__ = ["DEFAULT_ENV", "PETS", "PRESETS", "cli_main"]

DEFAULT_ENV = "mbrl/CartPoleSwingUp-v0"

# Settings that learn each task in a few minutes on 2 CPU cores (``mbrl train pets --env ID``
# picks them up; constructor arguments and CLI flags override). The reference setting of the
# PETS paper is the constructor default: 7 x 4 x 200 ensemble, 350 candidates, 35 elites,
# horizon 15, 5 iterations, 20 particles.
PRESETS: dict[str, dict[str, Any]] = {
    "mbrl/CartPoleSwingUp-v0": dict(
        # 3 hidden layers, not 2: measured (2026-12-14, 1 thread, shared 2-core EPYC) success
        # within 10 planned episodes on seeds 0/1/2 (first at episodes 9/9/8; ~100-107 s CPU per
        # run), vs seed 0 without success (return 26.1 at episode 10) with (200, 200). A 4x
        # planning budget (200 candidates, 10 particles) with (200, 200) was no better on seed 0
        # (10.8 at episode 5) and ~1.7x the CPU time.
        num_members=5, num_elites=5, hidden_sizes=(200, 200, 200), planning_horizon=15,
        optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
        # with a few hundred rows the default early stopping (20 % holdout, patience 10)
        # stops while the model still improves near upright; measured on seed 0: returns
        # 26.1 vs 10.7 at episode 10
        trainer_kwargs=dict(holdout_ratio=0.1, patience=25, max_epochs=600),
    ),
    "Pendulum-v1": dict(
        # horizon 25, not 15: measured (2026-12-14, 1 thread) mean return over episodes 6-10
        # of -188.6 / -119.6 / -193.2 on seeds 0/1/2 vs -197.8 / -123.2 / -200.6 at 15 (the
        # swing-ups from near the bottom gain most); 1.7x the model rows per action
        num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=25,
        optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
    ),
    "InvertedPendulum-v5": dict(
        num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=15,
        optim_steps=3, num_candidates=100, top_k=10, num_particles=5, episodes=5,
        initial_steps=100,
    ),
}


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


class PETS:
    """Probabilistic ensembles with trajectory sampling on a real environment.

    The loop: ``initial_episodes`` episodes with uniformly random actions, fit the
    :class:`~torchrl_mbrl.models.DynamicsModel` on all transitions, then each episode plans
    every action with :class:`~torchrl_mbrl.planners.PETSPlanner` in a
    :class:`~torchrl_mbrl.envs.ModelEnv`, executes it, stores the transition and retrains on
    the cadence ``retrain_every`` (episodes) / ``retrain_every_steps`` (transitions). Each
    retrain warm-starts from the current weights and logs holdout NLL and calibration.

    Args:
        env (str or gymnasium.Env or torchrl EnvBase): an env id (built with
            :func:`~torchrl_mbrl.envs.make_env`), a gymnasium env (wrapped in ``GymWrapper``)
            or a torchrl env over a gymnasium env (one episode at a time, batch size ``()``).
        seed (int, optional): seeds the env, the model, the planner and the random episodes.

    Keyword Args:
        task (Task, optional): the reward/termination; default ``get_task(env_id)``.
        num_members, num_elites, hidden_sizes: the ensemble (default 7, ``min(5,
            num_members)``, ``(200,) * 4``).
        planning_horizon, optim_steps, num_candidates, top_k, num_particles, propagation,
            objective, optimizer: the planner (see :class:`~torchrl_mbrl.planners.PETSPlanner`;
            defaults are the PETS paper's setting).
        planner_kwargs (dict, optional): any other :class:`PETSPlanner` keyword.
        initial_episodes (int): random-action episodes before the first fit (default 1).
        initial_steps (int): keep running random episodes until there are at least this many
            transitions (default 0).
        retrain_every (int): retrain after every ``retrain_every`` planned episodes (default 1).
        retrain_every_steps (int, optional): also retrain every that many transitions,
            mid-episode included.
        trainer_kwargs (dict, optional): for :class:`~torchrl_mbrl.models.EnsembleTrainer`
            (e.g. ``max_epochs``, ``patience``, ``batch_size``).
        max_episode_steps (int, optional): cap on episode length (default: the env's limit).
        out_dir (str or Path, optional): run directory for ``progress.csv``/``.json``,
            ``learning_curve.png``, ``config.json`` and the checkpoint ``model.pt`` (none when
            ``None``). Every file is written atomically; the directory's writability is
            checked before every episode, so a dead run dir stops the run within one episode.
        checkpoint_every (int): with ``out_dir``, save the agent to ``out_dir/model.pt``
            (:meth:`save`) after every that many episodes, random ones included (default 1;
            0 never).
        on_nonfinite (str): what to do with a real transition whose observation, action or
            reward is NaN/inf: ``"raise"`` (default) stops with a
            :class:`~torchrl_mbrl.checks.NonFiniteError` naming the env id, the env step
            (counted from 0 over the run) and the field, before anything learns from it;
            ``"drop"`` drops it (ending the episode when the next observation is the bad
            field) and counts it in the episode row's ``nonfinite_dropped``.
        progress (bool): show a progress bar over env steps.
        device: where the model and planner live (CPU default).

    Attributes:
        model (DynamicsModel), model_env (ModelEnv), planner (PETSPlanner), env (EnvBase),
        task (Task), rows (list of dict): one per finished episode.

    Examples:
        >>> agent = PETS("InvertedPendulum-v5", seed=0, num_members=3, hidden_sizes=(32,),
        ...              planning_horizon=5, optim_steps=2, num_candidates=20, top_k=4,
        ...              num_particles=2, max_episode_steps=20, progress=False,
        ...              trainer_kwargs={"max_epochs": 5})
        >>> rows = agent.learn(1)  # one random episode, then one planned
        >>> [(r["episode"], r["random"]) for r in rows], "holdout_nll" in rows[1]
        ([(0, True), (1, False)], True)
    """

    def __init__(
        self,
        env: str | gym.Env | EnvBase,
        seed: int | None = None,
        *,
        task: Task | None = None,
        num_members: int = 7,
        num_elites: int | None = None,
        hidden_sizes: Sequence[int] = (200, 200, 200, 200),
        planning_horizon: int = 15,
        optim_steps: int = 5,
        num_candidates: int = 350,
        top_k: int = 35,
        num_particles: int = 20,
        propagation: str = "tsinf",
        objective: str = "mean",
        optimizer: str = "cem",
        planner_kwargs: Mapping[str, Any] | None = None,
        initial_episodes: int = 1,
        initial_steps: int = 0,
        retrain_every: int = 1,
        retrain_every_steps: int | None = None,
        trainer_kwargs: Mapping[str, Any] | None = None,
        max_episode_steps: int | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        progress: bool = True,
        device: torch.device | str = "cpu",
        checkpoint_every: int = 1,
        on_nonfinite: OnNonFinite = "raise",
    ) -> None:
        if on_nonfinite not in ("raise", "drop"):
            raise ValueError(f"on_nonfinite must be 'raise' or 'drop', got {on_nonfinite!r}.")
        if checkpoint_every < 0:
            raise ValueError(f"checkpoint_every must be >= 0 (0: never), got {checkpoint_every}.")
        self.on_nonfinite: OnNonFinite = on_nonfinite
        self.checkpoint_every = int(checkpoint_every)
        if initial_episodes < 1:
            raise ValueError("initial_episodes must be >= 1 (the model needs data to fit).")
        if retrain_every < 1:
            raise ValueError(f"retrain_every must be >= 1 episode, got {retrain_every}.")
        if retrain_every_steps is not None and retrain_every_steps < 1:
            raise ValueError(f"retrain_every_steps must be >= 1, got {retrain_every_steps}.")
        self.seed = seed
        self.device = torch.device(device)
        self.env_id = env if isinstance(env, str) else _env_id_of(env)
        if isinstance(env, str):
            env = GymWrapper(make_env(env, seed=seed), device="cpu")
        elif isinstance(env, gym.Env):
            env = GymWrapper(env, device="cpu")
            if seed is not None:
                env.set_seed(seed)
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
        self.max_episode_steps = max_episode_steps or self._env_time_limit() or 1000
        self.initial_episodes = int(initial_episodes)
        self.initial_steps = int(initial_steps)
        self.retrain_every = int(retrain_every)
        self.retrain_every_steps = retrain_every_steps
        self.progress_bar = progress
        self.model_kwargs = dict(
            num_members=num_members,
            num_elites=min(5, num_members) if num_elites is None else num_elites,
            hidden_sizes=tuple(hidden_sizes),
            trainer_kwargs=dict(trainer_kwargs or {}),
        )
        seed_or_0 = 0 if seed is None else int(seed)
        self.model = DynamicsModel(
            task.obs_dim, task.action_dim, task=task, device=self.device,
            seed=None if seed is None else seed_or_0 + 1, **self.model_kwargs,
        )
        self.model_env = ModelEnv(
            self.model, task, action_low=self.action_low, action_high=self.action_high,
            propagation=propagation, device=self.device,
            seed=None if seed is None else seed_or_0 + 2,
        )
        self.planner_kwargs = dict(
            planning_horizon=planning_horizon,
            optim_steps=optim_steps,
            num_candidates=num_candidates,
            top_k=top_k,
            num_particles=num_particles,
            propagation=propagation,
            objective=objective,
            optimizer=optimizer,
            **dict(planner_kwargs or {}),
        )
        self.planner = PETSPlanner(
            self.model_env, seed=None if seed is None else seed_or_0 + 3, **self.planner_kwargs
        )
        self._rng = np.random.default_rng(None if seed is None else seed_or_0 + 4)
        self._obs: list[torch.Tensor] = []
        self._act: list[torch.Tensor] = []
        self._next_obs: list[torch.Tensor] = []
        self.rows: list[dict[str, Any]] = []
        self.env_steps = 0
        self.episodes_done = 0
        self._planned_episodes = 0
        self._steps_since_fit = 0
        self.fitted = False
        self._cpu_start = time.process_time()
        self.last_fit: dict[str, Any] = {}
        self.out_dir = Path(out_dir) if out_dir is not None else None
        self.logger: RunLogger | None = None
        if self.out_dir is not None:
            self.logger = RunLogger(
                self.out_dir, config=self.config(), title=f"PETS on {self.env_id}"
            )

    # -- configuration ------------------------------------------------------------------------
    def config(self) -> dict[str, Any]:
        """The settings of this run (written to ``config.json`` and kept by :meth:`save`)."""
        return dict(
            algo="pets",
            env_id=self.env_id,
            seed=self.seed,
            model=self.model_kwargs,
            planner=self.planner.settings(),
            initial_episodes=self.initial_episodes,
            initial_steps=self.initial_steps,
            retrain_every=self.retrain_every,
            retrain_every_steps=self.retrain_every_steps,
            max_episode_steps=self.max_episode_steps,
            on_nonfinite=self.on_nonfinite,
            device=str(self.device),
            torch_threads=torch.get_num_threads(),
        )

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
        # The reset observation has no transition to drop: it always raises.
        check_transition(env_id=env_id, step=self.env_steps, obs=td.get("observation"))
        for _ in range(self.max_episode_steps):
            if random:
                td.set("action", self._random_action().to(action_spec.dtype))
            else:
                start = time.perf_counter()
                td = self.planner(td)
                plan_time += time.perf_counter() - start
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
            ep_return += float(reward.sum())
            length += 1
            self._steps_since_fit += 1
            if self._has_success and ("next", "is_success") in td.keys(True):
                success = bool(td.get(("next", "is_success")).any())
            if bar is not None:
                bar.update(1)
            if (
                not random
                and self.retrain_every_steps is not None
                and self._steps_since_fit >= self.retrain_every_steps
            ):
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
        if self.on_nonfinite == "drop":
            row["nonfinite_dropped"] = dropped
        self.episodes_done += 1
        if not random:
            self._planned_episodes += 1
        return row

    @property
    def in_random_phase(self) -> bool:
        """Whether the next episode is a random-action one (before the first fit)."""
        return (
            self.episodes_done < self.initial_episodes or self.env_steps < self.initial_steps
        ) and not self.fitted

    def learn(self, num_episodes: int) -> list[dict[str, Any]]:
        """Run ``num_episodes`` planned episodes and return one row per episode run.

        A fresh agent first runs random-action episodes (``initial_episodes``, more while it
        has fewer than ``initial_steps`` transitions), fits the model, then plans; the random
        episodes are returned as rows too (``random=True``).

        Each row has ``episode``, ``return``, ``env_steps`` (cumulative), ``length``,
        ``random``, ``success`` (when the env reports ``info["is_success"]``), ``plan_ms``
        (mean planning time per action), ``model_rows_per_step`` (particle-steps through the
        model per action) and, when the model was refit after the episode, the fit's
        ``holdout_nll``, ``holdout_mse``, ``train_nll``, ``calibration_error``,
        ``coverage_50``/``coverage_90`` (standardised target units), ``epochs`` and
        ``fit_time_s``; ``cpu_time_s`` is the process CPU time so far (all threads) and
        ``wall_time_s`` the wall time since the run directory was created.
        """
        if num_episodes < 1:
            raise ValueError(f"num_episodes must be >= 1, got {num_episodes}.")
        new_rows = []
        bar = None
        if self.progress_bar:
            bar = tqdm(
                total=num_episodes * self.max_episode_steps, desc="PETS env steps",
                unit="step", dynamic_ncols=True,
            )
        try:
            planned = 0
            while planned < num_episodes:
                random = self.in_random_phase
                row = self.run_episode(random=random, bar=None if random else bar)
                if random:
                    refit = not self.in_random_phase
                else:
                    planned += 1
                    refit = self._planned_episodes % self.retrain_every == 0
                if refit and self._steps_since_fit > 0:
                    row.update(self.fit_model())
                    row.pop("elites", None)
                # process CPU seconds (all threads) since the agent was built: comparable
                # across runs when the machine is shared, unlike wall time
                row["cpu_time_s"] = time.process_time() - self._cpu_start
                self._log(row)
                new_rows.append(self.rows[-1])
                if (
                    self.out_dir is not None
                    and self.checkpoint_every
                    and self.episodes_done % self.checkpoint_every == 0
                ):
                    self.save(self.checkpoint_path)
                if bar is not None:
                    bar.set_postfix(ep=row["episode"], ret=f"{row['return']:.1f}")
        finally:
            if bar is not None:
                bar.close()
        return new_rows

    def _log(self, row: dict[str, Any]) -> None:
        row = {k: v for k, v in row.items() if v is not None}
        if self.logger is not None:
            self.logger.log(row)
            self.rows.append(self.logger.rows[-1])
            self.logger.plot()
        else:
            self.rows.append(row)

    # -- persistence --------------------------------------------------------------------------
    @property
    def checkpoint_path(self) -> Path | None:
        """``out_dir/model.pt``, written every ``checkpoint_every`` episodes (``None`` without
        a run directory)."""
        return None if self.out_dir is None else self.out_dir / "model.pt"

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save the dynamics model, its data, the planner settings, the rows and the config.

        The file holds only tensors and plain containers, written atomically (a failing write
        leaves the previous file intact) with :func:`torchrl_mbrl.io.save_checkpoint`.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        obs, act, next_obs = self.dataset()
        return save_checkpoint(
            {
                "config": self.config(),
                "planner_kwargs": self.planner_kwargs,
                "model_state": self.model.state_dict(),
                "data": {"obs": obs, "action": act, "next_obs": next_obs},
                "rows": self.rows,
                "episodes_done": self.episodes_done,
                "env_steps": self.env_steps,
                "fitted": self.fitted,
            },
            path,
            kind="pets",
        )

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: str | gym.Env | EnvBase | None = None,
        **kwargs: Any,
    ) -> PETS:
        """Rebuild an agent from :meth:`save` (``env`` defaults to the saved env id).

        The loaded agent plans with the saved model and settings and can keep learning.
        The file is read with ``torch.load(..., weights_only=True)``: it cannot run code.

        Raises:
            CheckpointError: a truncated/corrupt file, one that would need unpickling
                arbitrary objects, another algorithm's file (the message names its loader),
                or one that lacks what this version needs (naming the version that saved it).
        """
        state = load_checkpoint(
            path, kind="pets", loader="PETS.load",
            required=("config", "planner_kwargs", "model_state", "data"),
        )
        cfg = state["config"]
        planner_kwargs = dict(state["planner_kwargs"])
        core = {k: planner_kwargs.pop(k) for k in (
            "planning_horizon", "optim_steps", "num_candidates", "top_k", "num_particles",
            "propagation", "objective", "optimizer",
        )}
        args: dict[str, Any] = dict(
            num_members=cfg["model"]["num_members"],
            num_elites=cfg["model"]["num_elites"],
            hidden_sizes=tuple(cfg["model"]["hidden_sizes"]),
            trainer_kwargs=cfg["model"]["trainer_kwargs"],
            planner_kwargs=planner_kwargs,
            initial_episodes=cfg["initial_episodes"],
            initial_steps=cfg["initial_steps"],
            retrain_every=cfg["retrain_every"],
            retrain_every_steps=cfg["retrain_every_steps"],
            max_episode_steps=cfg["max_episode_steps"],
            on_nonfinite=cfg.get("on_nonfinite", "raise"),
            **core,
        )
        args.update(kwargs)
        agent = cls(env if env is not None else cfg["env_id"], seed=cfg["seed"], **args)
        agent.model.load_state_dict(state["model_state"])
        data = state["data"]
        agent._obs = list(data["obs"])
        agent._act = list(data["action"])
        agent._next_obs = list(data["next_obs"])
        agent.episodes_done = int(state["episodes_done"])
        agent.env_steps = int(state["env_steps"])
        agent.fitted = bool(state["fitted"])
        agent.rows = [dict(r) for r in state.get("rows", [])]
        return agent


# --------------------------------------------------------------------------------------------
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mbrl train pets",
        description=(
            "Train PETS (probabilistic ensemble + trajectory sampling + CEM/MPC). Without "
            f"options: {DEFAULT_ENV} at settings that learn in a few minutes on 2 CPU cores. "
            "Writes progress.csv/.json, learning_curve.png, config.json and model.pt to --out."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--env", default=DEFAULT_ENV, help="env id with a registered Task")
    p.add_argument("--episodes", type=int, default=None,
                   help="planned episodes, after the random ones (default: the env's preset, "
                        "else 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (default runs/pets/<env>-s<seed>)")
    g = p.add_argument_group("planner (default: the env's preset, else the PETS paper's)")
    g.add_argument("--horizon", type=int, default=None)
    g.add_argument("--iters", type=int, default=None, help="CEM iterations per action")
    g.add_argument("--candidates", type=int, default=None)
    g.add_argument("--top-candidates", dest="top_k", type=int, default=None,
                   help="CEM top-k: candidates the proposal is refitted to (not the "
                        "ensemble's --elite-members)")
    g.add_argument("--elites", dest="elites_deprecated", type=int, default=None,
                   help="deprecated alias of --top-candidates")
    g.add_argument("--particles", type=int, default=None)
    g.add_argument("--optimizer", choices=("cem", "icem"), default="cem")
    g.add_argument("--propagation", choices=("tsinf", "ts1", "expectation"), default="tsinf")
    g.add_argument("--objective", choices=("mean", "mean_std", "cvar", "worst"), default="mean")
    g.add_argument("--risk-coef", type=float, default=1.0, help="lambda of mean_std")
    g.add_argument("--cvar-level", type=float, default=0.1)
    g.add_argument("--epistemic-coef", type=float, default=0.0,
                   help="<0 penalises, >0 rewards ensemble disagreement (tsinf only)")
    g.add_argument("--disagreement-coef", type=float, default=0.0,
                   help="penalty on the ensemble's next-state disagreement along each "
                        "candidate's mean trajectory (an explicit risk choice; 0 = PETS)")
    g.add_argument("--bf16", action="store_true", help="plan under bfloat16 autocast")
    m = p.add_argument_group("model and loop")
    m.add_argument("--ensemble-size", type=int, default=None)
    m.add_argument("--elite-members", type=int, default=None)
    m.add_argument("--hidden", type=int, nargs="+", default=None, help="hidden layer widths")
    m.add_argument("--initial-episodes", type=int, default=1)
    m.add_argument("--initial-steps", type=int, default=None,
                   help="random transitions before the first fit (default: preset, else 0)")
    m.add_argument("--retrain-every", type=int, default=1, help="episodes between retrains")
    m.add_argument("--retrain-every-steps", type=int, default=None)
    m.add_argument("--max-episode-steps", type=int, default=None)
    m.add_argument("--max-epochs", type=int, default=None, help="cap on training epochs per fit")
    m.add_argument("--device", default="cpu")
    m.add_argument("--threads", type=int, default=1,
                   help="torch.set_num_threads (0 keeps torch's default); at these model "
                        "sizes a second thread buys little, and 1 reproduces the recorded runs")
    m.add_argument("--no-progress", action="store_true")
    m.add_argument("--no-save", action="store_true", help="do not write model.pt")
    return p


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``mbrl train pets [options]``: run PETS and write a run directory. Returns 0."""
    args = _parser().parse_args(list(argv or []))
    if args.elites_deprecated is not None:
        warnings.warn("--elites is deprecated; use --top-candidates (CEM's top-k, not the "
                      "ensemble's --elite-members).", DeprecationWarning, stacklevel=2)
        if args.top_k is None:
            args.top_k = args.elites_deprecated
    if args.threads:
        torch.set_num_threads(args.threads)
    preset = dict(PRESETS.get(args.env, {}))
    episodes = args.episodes or preset.pop("episodes", 10)
    preset.pop("episodes", None)
    overrides = dict(
        planning_horizon=args.horizon, optim_steps=args.iters, num_candidates=args.candidates,
        top_k=args.top_k, num_particles=args.particles, num_members=args.ensemble_size,
        num_elites=args.elite_members,
        hidden_sizes=tuple(args.hidden) if args.hidden else None,
        initial_steps=args.initial_steps,
    )
    kwargs = {**preset, **{k: v for k, v in overrides.items() if v is not None}}
    if "num_members" in kwargs and args.elite_members is None:
        kwargs["num_elites"] = min(kwargs.get("num_elites", 5), kwargs["num_members"])
    out = Path(args.out or Path("runs") / "pets" / f"{args.env.replace('/', '_')}-s{args.seed}")
    planner_kwargs: dict[str, Any] = dict(
        risk_coef=args.risk_coef, cvar_level=args.cvar_level, epistemic_coef=args.epistemic_coef,
        disagreement_coef=args.disagreement_coef,
    )
    if args.bf16:
        planner_kwargs["autocast_dtype"] = torch.bfloat16
    trainer_kwargs = dict(kwargs.pop("trainer_kwargs", {}))
    if args.max_epochs:
        trainer_kwargs["max_epochs"] = args.max_epochs
    agent = PETS(
        args.env, seed=args.seed, optimizer=args.optimizer, propagation=args.propagation,
        objective=args.objective, planner_kwargs=planner_kwargs, trainer_kwargs=trainer_kwargs,
        initial_episodes=args.initial_episodes, retrain_every=args.retrain_every,
        retrain_every_steps=args.retrain_every_steps, max_episode_steps=args.max_episode_steps,
        out_dir=out, progress=not args.no_progress, device=args.device, **kwargs,
    )
    if args.no_save:
        agent.checkpoint_every = 0
    rows = agent.learn(episodes)
    if not args.no_save:
        agent.save(out / "model.pt")
    _print_summary(agent, rows, out)
    return 0


def _print_summary(agent: PETS, rows: list[dict[str, Any]], out: Path) -> None:
    for r in rows:
        extra = f" success={r['success']}" if "success" in r else ""
        nll = r.get("holdout_nll")
        nll_s = f" holdout_nll={nll:.3f}" if isinstance(nll, float) and math.isfinite(nll) else ""
        plan = f" plan={r['plan_ms']:.0f}ms/step" if "plan_ms" in r else " (random)"
        print(f"episode {r['episode']:3d}  return {r['return']:9.2f}  steps {r['env_steps']:6d}"
              f"{plan}{extra}{nll_s}")
    print(f"run directory: {out}  (progress.csv, progress.json, learning_curve.png"
          + (", model.pt)" if (out / "model.pt").exists() else ")"))
    summary = {"env_id": agent.env_id, "episodes": len(agent.rows),
               "best_return": max(r["return"] for r in agent.rows)}
    atomic_write(out / "summary.json", json.dumps(summary, indent=2))
