"""The agent protocol: what PETS, PILCO and MBPO provide to ``mbrl train`` and the sweep.

The run-directory driver (:func:`~torchrl_mbrl.runs.run_dir.train_cli`), the registry
(:mod:`torchrl_mbrl.registry`) and the sweep's trials call nothing of an agent but the members
of :class:`Agent`. :class:`~torchrl_mbrl.runs.run_dir.RunDirMixin` implements the run-directory
half (``history``, ``write_checkpoint``, ``summary``, ``checkpoint_path``), and
:class:`~torchrl_mbrl.runs.persistence.CheckpointMixin` the one ``save``/``load`` path over a
declared checkpoint state (PETS, PILCO); an algorithm adds its ``config``, ``budget_done``,
``learn`` and ``from_config``, the one way to build it from a config.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, ClassVar, Protocol, runtime_checkable

__all__ = ["Agent", "missing_members", "require_agent"]


@runtime_checkable
class Agent(Protocol):
    """What every agent provides to the run-dir and sweep layers.

    Attributes:
        algo_name (str): ``"pets"``, ``"pilco"`` or ``"mbpo"`` (class attribute).
        checkpoint_name (str): the checkpoint's file name in the run directory (class
            attribute, e.g. ``"agent.pt"``).
        config: the agent's config (a :class:`~torchrl_mbrl._common.config.Config`); its
            budget field (``episodes``, ``trials``, ``steps``) is the whole run's budget.
        history (list of dict): one row per episode / trial / epoch so far.
        budget_done (int): how much of the budget has run.
        checkpoint_path (Path, optional): where :meth:`write_checkpoint` writes (``None``
            without a run directory).

    Examples:
        >>> class Incomplete:
        ...     algo_name = checkpoint_name = "x"
        >>> isinstance(Incomplete(), Agent)
        False
        >>> missing_members(Incomplete())[:3]
        ['budget_done', 'checkpoint_path', 'config']
    """

    algo_name: ClassVar[str]
    checkpoint_name: ClassVar[str]
    history: list[dict[str, Any]]

    @property
    def config(self) -> Any: ...

    @property
    def budget_done(self) -> int: ...

    @property
    def checkpoint_path(self) -> Path | None: ...

    def learn(self, *args: Any, **kwargs: Any) -> Any:
        """Run ``n`` more budget units (MBPO: ``total_timesteps``, SB3's ``learn``)."""
        ...

    def write_checkpoint(self) -> Path | None:
        """Save the agent and ``summary.json`` into its run directory."""
        ...

    def summary(self) -> dict[str, Any]:
        """The run's headline numbers (``summary.json``)."""
        ...

    def save(self, path: str | os.PathLike[str]) -> Any:
        """Write the agent to ``path``."""
        ...

    @classmethod
    def load(cls, path: str | os.PathLike[str], *args: Any, **kwargs: Any) -> Any:
        """The agent saved at ``path`` (a checkpoint file or a run directory)."""
        ...

    @classmethod
    def from_config(
        cls,
        env: Any,
        config: Any,
        *,
        seed: int | None = None,
        device: Any = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
    ) -> Any:
        """A fresh agent on ``env`` (an env id or an env) with exactly ``config`` (the
        algorithm's config object), seeded by ``seed``, on ``device``, writing its run
        directory to ``out_dir`` (``None``: none), which is refused when it already holds a
        run unless ``overwrite``: what the CLI, the registry and the sweep build."""
        ...


# the Protocol's members, read off its class body (declared once, above)
_MEMBERS = tuple(
    sorted(n for n in {**Agent.__annotations__, **vars(Agent)} if not n.startswith("_"))
)


def missing_members(agent: Any) -> list[str]:
    """The :class:`Agent` members that ``agent`` lacks, sorted (empty for an agent)."""
    missing = []
    for name in _MEMBERS:
        try:
            getattr(agent, name)
        except AttributeError:
            missing.append(name)
    return missing


def require_agent(agent: Any, where: str) -> Any:
    """``agent`` itself when it is an :class:`Agent`; else ``TypeError`` naming what it lacks.

    Args:
        agent: the object to check.
        where (str): who returned it (the error message's subject).

    Examples:
        >>> require_agent(object(), "build")
        Traceback (most recent call last):
        ...
        TypeError: build returned a object, not an Agent: it lacks algo_name, budget_done, ...
    """
    if not isinstance(agent, Agent):
        missing = ", ".join(missing_members(agent)) or "?"
        raise TypeError(
            f"{where} returned a {type(agent).__name__}, not an Agent: it lacks {missing} "
            "(see torchrl_mbrl.runs.agent.Agent)."
        )
    return agent
