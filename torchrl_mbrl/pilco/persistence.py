"""Saving and resuming a PILCO run: the checkpoint's state, written and read in one place.

:class:`PILCOCheckpoint` is mixed into :class:`~torchrl_mbrl.pilco.PILCO`: it owns what a
checkpoint holds (the config, the GP's data and hyperparameters, the controller, the rows,
the counters and every generator state), :meth:`~PILCOCheckpoint.save` and
:meth:`~PILCOCheckpoint.load`, and the run's clocks, which a resumed run continues.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
import torch

from torchrl_mbrl._common.serialization import load_checkpoint, save_checkpoint
from torchrl_mbrl.pilco.config import PILCOConfig
from torchrl_mbrl.runs.run_dir import RunDirMixin

if TYPE_CHECKING:
    from typing_extensions import Self

    from torchrl_mbrl.pilco.gp import GPDynamics
    from torchrl_mbrl.pilco.setups import PILCOSetup

__all__ = ["PILCOCheckpoint"]


def _plain(value: Any) -> Any:
    # numpy scalars -> Python numbers, arrays -> tensors: what weights_only loading accepts.
    if isinstance(value, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_plain(v) for v in value)
    return value


class PILCOCheckpoint(RunDirMixin):
    """Checkpoint state, :meth:`save` / :meth:`load` and the resumable clocks of a PILCO run.

    The trainer provides the attributes below (set in its ``__init__``); this class reads
    and restores them.
    """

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
        return {
            "env_np_random": self.env.unwrapped.np_random.bit_generator.state,
            "action_space": self.env.action_space.np_random.bit_generator.state,
            "env_seed_pending": self._env_seed_pending,
            "random_actions": self._rng.bit_generator.state,
            "gp": self.gp.generator.get_state(),
            "restarts": self._restart_generator.get_state(),
        }

    def _set_rng_state(self, state: dict[str, Any]) -> None:
        self.env.unwrapped.np_random.bit_generator.state = state["env_np_random"]
        self.env.action_space.np_random.bit_generator.state = state["action_space"]
        self._env_seed_pending = state["env_seed_pending"]
        self._rng.bit_generator.state = state["random_actions"]
        self.gp.generator.set_state(state["gp"])
        self._restart_generator.set_state(state["restarts"])

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save everything the run needs to continue as the same run to ``path``.

        The config's dict, env id and seed, the GP's data and hyperparameters, the
        controller, the rows, the counters and every generator state (the env's
        ``np_random`` and action space, the random actions, the GP's subset draws, the
        restarts). Arrays are stored as tensors and the rest as plain containers, written
        atomically with :func:`torchrl_mbrl._common.serialization.save_checkpoint`, so
        :meth:`load` reads the file with ``torch.load(..., weights_only=True)`` and a failing
        write keeps the previous file.
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        state = {
            "config": self.config.to_dict(), "env_id": self.env_id, "seed": self.seed,
            "controller_class": type(self.controller).__qualname__,
            "controller": self.controller.state_dict(),
            "gp": self.gp.get_state() if self.gp.is_fitted else None,
            "inputs": _plain(self.inputs), "targets": _plain(self.targets),
            "rows": _plain(self.history), "trial": self.trial, "env_steps": self.env_steps,
            "rng": self._rng_state(),
        }
        return save_checkpoint(state, path, kind="pilco")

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
        state = load_checkpoint(
            file, kind="pilco", loader="PILCO.load",
            required=("config", "env_id", "controller", "gp", "inputs", "targets", "rng"),
        )
        if out_dir is None and Path(path).is_dir():
            out_dir = path
        config = PILCOConfig.from_dict(state["config"]).replace(**overrides)
        if config.controller not in ("rbf", "linear") and controller is None:
            raise ValueError(
                f"{file} was trained with a custom controller ({config.controller}): pass one "
                "of that class as PILCO.load(..., controller=...)."
            )
        kwargs: dict[str, Any] = {} if controller is None else {"controller": controller}
        agent = cls(
            state["env_id"] if env is None else env, config, seed=state["seed"],
            device="cpu" if device is None else device, setup=setup, **kwargs,
        )
        agent.config = config  # keep the saved controller name (a module passed is renamed)
        agent.controller.load_state_dict(state["controller"])
        if state["gp"] is not None:
            agent.gp.load_state({k: (None if v is None else v.to(agent.device))
                                 for k, v in state["gp"].items()})
        agent.inputs = [np.asarray(t.numpy()) for t in state["inputs"]]
        agent.targets = [np.asarray(t.numpy()) for t in state["targets"]]
        agent.trial, agent.env_steps = int(state["trial"]), int(state["env_steps"])
        agent._set_rng_state(state["rng"])
        rows = [dict(r) for r in state["rows"]]
        agent._open_run_dir(out_dir, config.to_dict(), title=f"PILCO on {agent.env_id}",
                            x_key="trial", rows=rows)
        agent._clock(rows[-1] if rows else None)
        return agent

