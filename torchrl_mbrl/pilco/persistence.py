"""Saving and resuming a PILCO run: the checkpoint's state, declared in one place.

:class:`PILCOCheckpoint` is mixed into :class:`~torchrl_mbrl.pilco.PILCO`: it declares what a
checkpoint holds (the config, the GP's data and hyperparameters, the controller, the rows,
the counters and every generator state) for the one persistence path
(:class:`~torchrl_mbrl.runs.persistence.CheckpointMixin`: ``save``, and
:meth:`~PILCOCheckpoint.load` through it), and keeps the run's clocks, which a resumed run
continues.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, ClassVar

import gymnasium as gym
import numpy as np
import torch

from torchrl_mbrl._common.plain import to_plain
from torchrl_mbrl.pilco.config import PILCOConfig
from torchrl_mbrl.runs.persistence import (
    CheckpointMixin,
    generator_state,
    gym_rng_state,
    module_state,
    set_generator_state,
    set_gym_rng_state,
)

if TYPE_CHECKING:
    from typing_extensions import Self

    from torchrl_mbrl.pilco.gp import GPDynamics
    from torchrl_mbrl.pilco.setups import PILCOSetup

__all__ = ["PILCOCheckpoint"]


class PILCOCheckpoint(CheckpointMixin):
    """Checkpoint state, :meth:`load` and the resumable clocks of a PILCO run.

    The trainer provides the attributes below (set in its ``__init__``); this class declares
    and restores them (:meth:`checkpoint_state`, :meth:`load_checkpoint_state`).
    """

    config_class = PILCOConfig
    checkpoint_required: ClassVar[tuple[str, ...]] = (
        "config", "env_id", "controller", "gp", "inputs", "targets", "rng",
    )
    run_dir_x_key: ClassVar[str] = "trial"

    config: PILCOConfig
    env: gym.Env
    env_id: str
    seed: int | None
    controller: torch.nn.Module
    gp: GPDynamics
    inputs: list[np.ndarray]
    targets: list[np.ndarray]
    trial: int
    env_steps: int
    device: torch.device
    _env_seed_pending: int | None
    _rng: np.random.Generator
    _restart_generator: torch.Generator

    def _clock(self, last: dict[str, Any] | None) -> None:
        # wall/cpu time of the run continue from the last row of a resumed run
        last = last or {}
        self._wall0 = time.perf_counter() - float(last.get("wall_time_s") or 0.0)
        self._cpu0 = time.process_time() - float(last.get("cpu_time_s") or 0.0)

    def _rng_state(self) -> dict[str, Any]:
        """Every generator the run draws from (restored by :meth:`load`)."""
        env = gym_rng_state(self.env)
        return {
            "env_np_random": env["np_random"],
            "action_space": env["action_space"],
            "env_seed_pending": self._env_seed_pending,
            "random_actions": generator_state(self._rng),
            "gp": generator_state(self.gp.generator),
            "restarts": generator_state(self._restart_generator),
        }

    def _set_rng_state(self, state: Mapping[str, Any]) -> None:
        set_gym_rng_state(
            self.env, {"np_random": state["env_np_random"], "action_space": state["action_space"]}
        )
        self._env_seed_pending = state["env_seed_pending"]
        set_generator_state(self._rng, state["random_actions"])
        set_generator_state(self.gp.generator, state["gp"])
        set_generator_state(self._restart_generator, state["restarts"])

    def checkpoint_state(self) -> dict[str, Any]:
        """Everything the run needs to continue as the same run.

        The config's dict, env id and seed, the GP's data and hyperparameters, the
        controller, the rows, the counters and every generator state (the env's
        ``np_random`` and action space, the random actions, the GP's subset draws, the
        restarts). Arrays are stored as tensors and the rest as plain containers
        (:func:`~torchrl_mbrl._common.plain.to_plain` with ``leaves="torch"``), so
        :meth:`load` reads the file with ``torch.load(..., weights_only=True)``.
        """

        def tensors(value: Any) -> Any:
            return to_plain(value, leaves="torch", sequences="keep")

        return {
            "config": self.config.to_dict(), "env_id": self.env_id, "seed": self.seed,
            "controller_class": type(self.controller).__qualname__,
            "controller": module_state(self.controller),
            "gp": self.gp.get_state() if self.gp.is_fitted else None,
            "inputs": tensors(self.inputs), "targets": tensors(self.targets),
            "rows": tensors(self.history), "trial": self.trial, "env_steps": self.env_steps,
            "rng": self._rng_state(),
        }

    def load_checkpoint_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`checkpoint_state` into a freshly built trainer (clocks included)."""
        self.controller.load_state_dict(state["controller"])
        if state["gp"] is not None:
            self.gp.load_state({k: (None if v is None else v.to(self.device))
                                for k, v in state["gp"].items()})
        self.inputs = [np.asarray(t.numpy()) for t in state["inputs"]]
        self.targets = [np.asarray(t.numpy()) for t in state["targets"]]
        self.trial, self.env_steps = int(state["trial"]), int(state["env_steps"])
        self._set_rng_state(state["rng"])
        self.history = [dict(r) for r in state["rows"]]
        self._clock(self.history[-1] if self.history else None)

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        env: str | gym.Env | None = None,
        *,
        device: str | torch.device | None = None,
        out_dir: str | os.PathLike[str] | None = None,
        setup: PILCOSetup | None = None,
        controller: torch.nn.Module | None = None,
        **overrides: Any,
    ) -> Self:
        """Rebuild a trainer from :meth:`save` or a run directory (``env``: the saved id).

        A run directory's checkpoint (``agent.pt``) resumes the run: the agent keeps writing
        to that directory, and ``learn`` continues with every generator where the
        checkpoint left it, so the run ends as an uninterrupted one would (bitwise on CPU).
        A file gives an agent without a run directory unless ``out_dir`` is passed.

        Args:
            path: a run directory or a checkpoint file.
            env: the env (id or instance; default: the saved env id, freshly made).

        Keyword Args:
            device: default CPU.
            out_dir: where the loaded agent writes (default: the run directory ``path``).
            setup: the :class:`PILCOSetup` of a custom env.
            controller: the controller module of a run that used a custom one (its saved
                parameters are loaded into it).
            **overrides: config fields that change how the run continues (``progress``,
                ``trials``, ``stop_on_success``, ...).

        The file is read with ``torch.load(..., weights_only=True)``: it cannot run code.

        Raises:
            CheckpointError: a truncated/corrupt file, one that would need unpickling
                arbitrary objects (files from before 0.1.0 held numpy arrays: re-create them),
                another algorithm's file (the message names its loader), or one that lacks
                what this version needs (files from before the config, 0.2: re-create them).
        """
        file = cls.checkpoint_file(path)

        def build(state: dict[str, Any]) -> Self:
            config = PILCOConfig.from_dict(state["config"]).replace(**overrides)
            if config.controller not in ("rbf", "linear") and controller is None:
                raise ValueError(
                    f"{file} was trained with a custom controller ({config.controller}): pass "
                    "one of that class as PILCO.load(..., controller=...)."
                )
            kwargs: dict[str, Any] = {} if controller is None else {"controller": controller}
            agent = cls(
                state["env_id"] if env is None else env, config, seed=state["seed"],
                device="cpu" if device is None else device, setup=setup, **kwargs,
            )
            agent.config = config  # keep the saved controller name (a module passed is renamed)
            return agent

        return cls.load_with(path, build, out_dir=out_dir)
