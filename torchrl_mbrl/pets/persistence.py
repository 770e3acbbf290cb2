"""PETS's checkpoint: the state a resumed run needs to be the same run, declared for the one
persistence path (:class:`~torchrl_mbrl.runs.persistence.CheckpointMixin`), whose
:meth:`~PETSCheckpoint.save` writes it; :meth:`~PETSCheckpoint.load` rebuilds the agent."""

from __future__ import annotations

import os
import time
import warnings
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import EnvBase

from torchrl_mbrl._common.serialization import CheckpointError
from torchrl_mbrl.envs import Task
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets.config import PETSConfig
from torchrl_mbrl.pets.terminal_value import ValueLearner
from torchrl_mbrl.planners import PETSPlanner
from torchrl_mbrl.runs.persistence import (
    CheckpointMixin,
    generator_state,
    gym_rng_state,
    module_state,
    set_generator_state,
    set_gym_rng_state,
)

if TYPE_CHECKING:
    from torchrl_mbrl.envs.model_env import ModelEnv
    from torchrl_mbrl.pets.loop import PETS

__all__ = ["PETSCheckpoint"]


class PETSCheckpoint(CheckpointMixin):
    """Save and load of :class:`~torchrl_mbrl.pets.PETS` (its base class): one file, ``kind``
    ``"pets"``, holding tensors and plain containers only.

    The state it reads and writes is the agent's, declared here (:meth:`checkpoint_state`,
    :meth:`load_checkpoint_state`); :class:`PETS` builds it.
    """

    config_class = PETSConfig
    checkpoint_required: ClassVar[tuple[str, ...]] = (
        "config", "env_id", "model", "device_rngs", "planner", "data", "rows", "counters",
    )

    config: PETSConfig
    env: EnvBase
    env_id: str | None
    seed: int | None
    device: torch.device
    model: DynamicsModel
    model_env: ModelEnv
    planner: PETSPlanner
    value: ValueLearner | None
    history: list[dict[str, Any]]
    episodes_done: int
    env_steps: int
    fitted: bool
    _rng: np.random.Generator
    _lens_gen: torch.Generator
    _obs: list[torch.Tensor]
    _act: list[torch.Tensor]
    _next_obs: list[torch.Tensor]
    _planned_episodes: int
    _steps_since_fit: int
    _cpu_offset: float
    _cpu_start: float
    _wall_offset: float
    _wall_start: float

    def dataset(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """All real transitions so far (the agent's: :meth:`PETS.dataset`)."""
        raise NotImplementedError

    def _gym_env(self) -> gym.Env | None:
        inner = getattr(self.env, "_env", None)  # torchrl's GymWrapper keeps it here
        return inner if isinstance(inner, gym.Env) else None

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything a resumed run needs to be the same run: the config, the model
        (weights, normalisers, elites, the trainer's Adam state), the learned terminal value's
        networks, optimisers and generator (with ``terminal_value`` on), every random stream (the
        model's, the trainer's, the model env's, the planner's, the random actions' and the
        gym env's ``np_random`` and action-space RNGs), the planner's warm start (so a loaded
        agent plans the same next action), the data, the counters and the rows.

        Torch's global RNG is not saved: nothing in the loop draws from it. A torchrl env that
        wraps no gymnasium env keeps its own RNG (not saved).
        """
        obs, act, next_obs = self.dataset()
        model = self.model
        gym_env = self._gym_env()
        return {
            "config": self.config.to_dict(),
            "env_id": self.env_id,
            "seed": self.seed,
            "model": {
                "state_dict": module_state(model),
                "optimizer": model.trainer.optimizer.state_dict(),
                "trainer_rng": generator_state(model.trainer.generator),
            },
            "device_rngs": {
                "device": self.device.type,
                "model": generator_state(model.generator),
                "model_env": generator_state(self.model_env.generator),
            },
            "planner": self.planner.warm_start_state(),
            "lenses_rng": generator_state(self._lens_gen),
            "value": None if self.value is None else self.value.checkpoint_state(),
            "random_actions_rng": generator_state(self._rng),
            "env_rng": None if gym_env is None else gym_rng_state(gym_env),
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

    def load_checkpoint_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`checkpoint_state` into a freshly built agent (the model/planner
        generators only on the device type that saved them)."""
        m = state["model"]
        self.model.load_state_dict(m["state_dict"])
        self.model.trainer.optimizer.load_state_dict(m["optimizer"])
        set_generator_state(self.model.trainer.generator, m["trainer_rng"])
        rngs = state["device_rngs"]
        if rngs["device"] == self.device.type:
            set_generator_state(self.model.generator, rngs["model"])
            set_generator_state(self.model_env.generator, rngs["model_env"])
            self.planner.load_warm_start_state(state["planner"])
            if state.get("lenses_rng") is not None:  # absent in checkpoints before the lenses
                set_generator_state(self._lens_gen, state["lenses_rng"])
        else:
            self.planner.total_model_rows = int(state["planner"]["total_model_rows"])
            warnings.warn(
                f"the checkpoint's model/planner generators are {rngs['device']} generators; "
                f"on {self.device.type} they restart from the seed (the run continues, but "
                "not as the same random stream).", RuntimeWarning, stacklevel=4,
            )
        set_generator_state(self._rng, state["random_actions_rng"])
        gym_env = self._gym_env()
        if state.get("env_rng") is not None and gym_env is not None:
            set_gym_rng_state(gym_env, state["env_rng"])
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

        def build(state: dict[str, Any]) -> PETS:
            return cls(
                env if env is not None else state["env_id"],
                PETSConfig.from_dict(state["config"]), seed=state.get("seed"),
                device=device if device is not None else "cpu", task=task,
                value_function=value_function, **overrides,
            )

        return cls.load_with(path, build, out_dir=out_dir)  # type: ignore[return-value]
