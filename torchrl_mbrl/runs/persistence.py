"""One persistence path for the agents that write a run directory (PETS, PILCO).

An agent *declares* its checkpoint state and :class:`CheckpointMixin` does the rest:

- :meth:`~CheckpointMixin.checkpoint_state` returns what a resumed run needs to be the same
  run, as tensors and plain containers: the config's dict, the history, every generator's
  state (:func:`generator_state`, :func:`gym_rng_state`), module state dicts
  (:func:`module_state`), the data and other tensors, the counters;
- :meth:`~CheckpointMixin.load_checkpoint_state` puts that state back into a freshly built
  agent;
- :meth:`~CheckpointMixin.save` writes it, and :meth:`~CheckpointMixin.load_with` reads it,
  rebuilds the agent, restores it and continues its run directory. Both go through
  :func:`torchrl_mbrl._common.serialization.save_checkpoint` /
  :func:`~torchrl_mbrl._common.serialization.load_checkpoint`: one file tagged with the
  agent's kind (:attr:`~torchrl_mbrl.runs.run_dir.RunDirMixin.algo_name`) and the package
  version, written atomically, read with ``torch.load(..., weights_only=True)`` (it cannot
  run code), refused with a message naming the right loader when it is another kind's.

The layout of the file is the agent's: its :meth:`~CheckpointMixin.checkpoint_state` dict,
top-level keys and all, is what ``torch.save`` writes (plus the kind/version header).

Examples:
    >>> import tempfile, torch
    >>> class Counter(CheckpointMixin):
    ...     algo_name = "counter"
    ...     checkpoint_required = ("count", "rng")
    ...     def __init__(self):
    ...         self.count, self.gen = 0, torch.Generator().manual_seed(0)
    ...         self.out_dir, self.logger, self.history = None, None, []
    ...     def checkpoint_state(self):
    ...         return {"count": self.count, "rng": generator_state(self.gen)}
    ...     def load_checkpoint_state(self, state):
    ...         self.count = int(state["count"])
    ...         set_generator_state(self.gen, state["rng"])
    >>> a = Counter()
    >>> a.count = 3; _ = torch.rand(2, generator=a.gen)
    >>> path = a.save(tempfile.mkdtemp() + "/counter.pt")
    >>> b = Counter.load_with(path, lambda state: Counter())
    >>> b.count, torch.equal(torch.rand(2, generator=b.gen), torch.rand(2, generator=a.gen))
    (3, True)
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar, TypeVar

import numpy as np
import torch

from torchrl_mbrl._common.serialization import load_checkpoint, save_checkpoint
from torchrl_mbrl.runs.run_dir import RunDirMixin

if TYPE_CHECKING:
    import gymnasium as gym

__all__ = [
    "CheckpointMixin",
    "generator_state",
    "gym_rng_state",
    "module_state",
    "set_generator_state",
    "set_gym_rng_state",
]

A = TypeVar("A", bound="CheckpointMixin")


def generator_state(generator: torch.Generator | np.random.Generator) -> Any:
    """The state of a torch generator (a uint8 tensor) or a numpy one (its bit generator's
    state dict): what :func:`set_generator_state` restores."""
    if isinstance(generator, np.random.Generator):
        return generator.bit_generator.state
    return generator.get_state()


def set_generator_state(generator: torch.Generator | np.random.Generator, state: Any) -> None:
    """Restore :func:`generator_state` into ``generator`` (of the same kind)."""
    if isinstance(generator, np.random.Generator):
        generator.bit_generator.state = state
    else:
        generator.set_state(state)


def gym_rng_state(env: gym.Env) -> dict[str, Any]:
    """A gymnasium env's random streams: ``{"np_random": ..., "action_space": ...}``, the
    unwrapped env's ``np_random`` and the action space's."""
    return {
        "np_random": env.unwrapped.np_random.bit_generator.state,
        "action_space": env.action_space.np_random.bit_generator.state,
    }


def set_gym_rng_state(env: gym.Env, state: Mapping[str, Any]) -> None:
    """Restore :func:`gym_rng_state` into ``env``. A seed a
    :class:`~torchrl_mbrl.envs.SeedOnFirstReset` in its wrappers still holds for the first
    reset is dropped: the restored streams replace it."""
    import gymnasium

    from torchrl_mbrl.envs.wrappers import SeedOnFirstReset

    env.unwrapped.np_random.bit_generator.state = state["np_random"]
    env.action_space.np_random.bit_generator.state = state["action_space"]
    inner: Any = env
    while isinstance(inner, gymnasium.Wrapper):
        if isinstance(inner, SeedOnFirstReset):
            inner.drop_pending_seed()
        inner = inner.env


def module_state(module: torch.nn.Module) -> dict[str, torch.Tensor]:
    """``module``'s state dict as detached CPU tensors (``load_state_dict`` moves them back)."""
    return {k: v.detach().cpu() for k, v in module.state_dict().items()}


class CheckpointMixin(RunDirMixin):
    """Save and load through the agent's declared checkpoint state (the module's summary).

    Subclasses implement :meth:`checkpoint_state` and :meth:`load_checkpoint_state`, and set
    :attr:`checkpoint_required` (the top-level entries a file must have to be loaded) and
    :attr:`run_dir_x_key`; their ``load`` classmethod builds the agent from the state and
    hands over to :meth:`load_with`. The run directory is opened by :meth:`open_run_dir`,
    both by a fresh agent and by a loaded one (which continues the saved rows).

    Class attributes:
        checkpoint_required (tuple of str): the entries :meth:`read_checkpoint` requires.
        run_dir_x_key (str): the learning curve's x axis (``"env_steps"``, ``"trial"``).
    """

    checkpoint_required: ClassVar[tuple[str, ...]] = ()
    run_dir_x_key: ClassVar[str] = "env_steps"
    #: the agent's config class (:meth:`from_config` refuses any other)
    config_class: ClassVar[type]

    config: Any
    env_id: str | None

    @classmethod
    def from_config(
        cls,
        env: Any,
        config: Any,
        *,
        seed: int | None = None,
        device: torch.device | str = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
    ) -> Any:
        """A fresh agent on ``env`` with exactly ``config`` (a :attr:`config_class`): the one
        way the CLI, the registry and the sweep build it
        (:meth:`torchrl_mbrl.runs.agent.Agent.from_config`).

        Args:
            env: an env id or env, as the agent's constructor takes it.
            config: the run's settings, used as they are.

        Keyword Args:
            seed (int, optional): the run's seed.
            device (torch.device or str): where the agent keeps its tensors.
            out_dir (str or Path, optional): the run directory.
            overwrite (bool): replace a run already in ``out_dir``.
        """
        if not isinstance(config, cls.config_class):
            raise TypeError(
                f"config must be a {cls.config_class.__name__}, got {type(config).__name__}."
            )
        return cls(env, config, seed=seed, device=device, out_dir=out_dir,  # type: ignore[call-arg]
                   overwrite=overwrite)

    # -- the declared state ----------------------------------------------------------------
    def checkpoint_state(self) -> dict[str, Any]:
        """Everything a resumed run needs, as tensors and plain containers (the file's
        top-level entries)."""
        raise NotImplementedError

    def load_checkpoint_state(self, state: Mapping[str, Any]) -> None:
        """Restore :meth:`checkpoint_state` into this (freshly built) agent, rows included."""
        raise NotImplementedError

    # -- the one save / load ----------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write :meth:`checkpoint_state` to ``path`` (parents created), tagged with
        :attr:`algo_name`, atomically: a failing write leaves the previous file intact."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        return save_checkpoint(self.checkpoint_state(), path, kind=self.algo_name)

    @classmethod
    def checkpoint_loader(cls) -> str:
        """How error messages name this loader (``"PETS.load"``)."""
        return f"{cls.algo_name.upper()}.load"

    @classmethod
    def read_checkpoint(cls, path: str | os.PathLike[str]) -> dict[str, Any]:
        """The state saved at ``path`` (a checkpoint file or a run directory).

        Raises:
            CheckpointError: a truncated/corrupt file, one that would need unpickling
                arbitrary objects, another kind's file (naming its loader) or one without an
                entry of :attr:`checkpoint_required` (naming the version that saved it).
        """
        return load_checkpoint(
            cls.checkpoint_file(path), kind=cls.algo_name, loader=cls.checkpoint_loader(),
            required=cls.checkpoint_required,
        )

    @classmethod
    def load_with(
        cls: type[A],
        path: str | os.PathLike[str],
        build: Callable[[dict[str, Any]], A],
        *,
        out_dir: str | os.PathLike[str] | None = None,
    ) -> A:
        """Read ``path``'s state, ``build(state)`` a fresh agent (no run directory), restore
        the state into it and open its run directory: ``out_dir``, else ``path`` itself when
        it is a run directory (the loaded agent keeps writing there), else none."""
        run_dir = Path(path) if Path(path).is_dir() else None
        state = cls.read_checkpoint(path)
        agent = build(state)
        agent.load_checkpoint_state(state)
        target = out_dir if out_dir is not None else run_dir
        if target is not None:
            agent.open_run_dir(target, rows=agent.history)
        return agent

    # -- the run directory ----------------------------------------------------------------
    def run_dir_title(self) -> str:
        """The learning curve's title: ``"<ALGO> on <env id>"``."""
        return f"{self.algo_name.upper()} on {self.env_id}"

    def open_run_dir(
        self,
        out_dir: str | os.PathLike[str] | None,
        *,
        rows: list[dict[str, Any]] | None = None,
        overwrite: bool = False,
    ) -> None:
        """Open the run directory ``out_dir`` (``None``: none) with the config's dict: a fresh
        run (``rows=None``) is refused where a run is unless ``overwrite``; ``rows`` continue
        a loaded one (:meth:`~torchrl_mbrl.runs.run_dir.RunDirMixin._open_run_dir`)."""
        self._open_run_dir(
            out_dir, self.config.to_dict(), title=self.run_dir_title(), x_key=self.run_dir_x_key,
            rows=rows, overwrite=overwrite,
        )
