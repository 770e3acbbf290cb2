"""The one algorithm registry: name -> config, agent, CLI, budget, and how to build and resume.

``mbrl train`` (:mod:`torchrl_mbrl.cli`) and the sweep's trials (:mod:`torchrl_mbrl.sweep`)
read the same table, so an agent is built, resumed and trained the same way by both. The
registry sits above the algorithms and below the sweep: it names their modules as strings and
imports them on first use (:mod:`importlib`), so importing it imports no algorithm, and it is
the one module of ``torchrl_mbrl`` that reaches ``sb3_mbrl`` (MBPO and its SAC baseline).

Examples:
    >>> from torchrl_mbrl import registry
    >>> list(registry.ALGORITHMS)
    ['pets', 'pilco', 'mbpo', 'sac']
    >>> sorted(registry.train_commands())
    ['mbpo', 'pets', 'pilco']
    >>> algo = registry.get("sac")
    >>> algo.budget_field, algo.budget_key, algo.overrides
    ('steps', 'env_steps', (('model_based', False),))
    >>> registry.get("ppo")
    Traceback (most recent call last):
    ...
    ValueError: unknown algorithm 'ppo'; choose one of pets, pilco, mbpo, sac.
"""

from __future__ import annotations

import dataclasses
import importlib
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

from torchrl_mbrl.runs.agent import Agent, require_agent

if TYPE_CHECKING:
    from torchrl_mbrl._common.config import Config

__all__ = ["ALGORITHMS", "Algorithm", "get", "train_commands"]


@dataclasses.dataclass(frozen=True)
class Algorithm:
    """One algorithm: where its agent, config and CLI live and how it is built and resumed.

    Attributes:
        name (str): the registry's name (``"sac"`` is MBPO's SAC baseline:
            ``MBPOConfig(model_based=False)``, same agent, rows and run directory).
        module (str): the module with the agent and config classes.
        agent (str): the agent class's name.
        config (str): the config class's name.
        budget_field (str): the config field ``learn(n)`` counts (``"episodes"``, ...).
        budget_key (str): the row key a report uses as the budget axis (``"planned_episode"``
            is derived: the count of non-random PETS episodes).
        cli (str, optional): the module whose ``cli_main(argv) -> int`` is ``mbrl train
            <name>``; ``None`` for an algorithm reached through another's command (``sac``:
            ``mbrl train mbpo --algo sac``).
        overrides (tuple): config overrides that define the algorithm (``sac``:
            ``model_based=False``), applied by :meth:`make_config`.
        sb3 (bool): a stable-baselines3 algorithm (MBPO's SAC subclass): built as
            ``Agent(config.policy, env_id, config=config, ...)``, learns in epochs of
            ``epoch_length`` env steps with SB3's ``progress_bar`` argument.
    """

    name: str
    module: str
    agent: str
    config: str
    budget_field: str
    budget_key: str
    cli: str | None = None
    overrides: tuple[tuple[str, Any], ...] = ()
    sb3: bool = False

    # -- classes --------------------------------------------------------------------------------
    def agent_cls(self) -> Any:
        """The agent class (imports its module)."""
        return getattr(importlib.import_module(self.module), self.agent)

    def config_cls(self) -> Any:
        """The config class (imports its module)."""
        return getattr(importlib.import_module(self.module), self.config)

    def make_config(
        self, env_id: str | None, overrides: Mapping[str, Any] | None = None, **fixed: Any
    ) -> Any:
        """``Config.for_env(env_id).replace(**fixed, **self.overrides, **overrides)``.

        ``fixed`` are the caller's own settings (the sweep's ``progress=False``). Unknown
        names raise ``TypeError``, and so does a name given twice (an override of a ``fixed``
        setting or of one of :attr:`overrides`).
        """
        return self.config_cls().for_env(env_id).replace(
            **fixed, **dict(self.overrides), **dict(overrides or {})
        )

    # -- agents ---------------------------------------------------------------------------------
    def build(
        self,
        env_id: str,
        config: Config,
        *,
        seed: int | None,
        device: str = "cpu",
        out_dir: str | os.PathLike[str] | None = None,
        overwrite: bool = False,
    ) -> Agent:
        """A fresh agent for ``env_id`` with ``config``, writing its run directory to
        ``out_dir`` (``None``: no run directory); ``overwrite`` replaces a run already there
        (:func:`~torchrl_mbrl.runs.guard.claim_run_dir`)."""
        # the agent's one constructor from a config (Agent.from_config)
        agent = self.agent_cls().from_config(
            env_id, config, seed=seed, device=device, out_dir=out_dir, overwrite=overwrite
        )
        return require_agent(agent, f"{self.module}.{self.agent}")

    def resume(
        self, run_dir: str | os.PathLike[str], *, device: str | None = None, **overrides: Any
    ) -> Agent:
        """The agent saved in ``run_dir`` (its checkpoint), continuing that run directory.

        Args:
            run_dir (str or Path): a run directory (or the checkpoint file itself).

        Keyword Args:
            device (str, optional): the torch device (``None``: the agent's ``load`` default;
                ``"cpu"`` for an SB3 agent, as ``mbrl train`` uses).
            **overrides: config fields a resumed run may change (the budget field,
                ``progress``): keywords of the agent's ``load``; an SB3 agent gets them as a
                replaced config.
        """
        cls = self.agent_cls()
        where = f"{self.module}.{self.agent}.load"
        if not self.sb3:
            return require_agent(cls.load(run_dir, device=device, **overrides), where)
        agent = require_agent(cls.load(run_dir, device=device or "cpu"), where)
        if overrides:
            config = agent.config.replace(**overrides)
            if config != agent.config:
                agent.config = config
        return agent

    def learn(self, agent: Agent, n: int) -> Agent:
        """``agent.learn(n)`` (an SB3 agent with its progress bar as ``config.progress``)."""
        if self.sb3:
            return agent.learn(n, progress_bar=agent.config.progress)  # type: ignore[call-arg]
        return agent.learn(n)

    def learn_unit(self, agent: Agent) -> int:
        """The budget of one report of a sweep trial: 1 episode / trial, or one SB3 epoch of
        ``config.epoch_length`` env steps."""
        if self.sb3:
            return int(agent.config.epoch_length)
        return 1

    def checkpoint_name(self) -> str:
        """The agent's checkpoint file name in its run directory (``agent.pt``, ...)."""
        return str(self.agent_cls().checkpoint_name)

    # -- CLI ------------------------------------------------------------------------------------
    def cli_main(self, argv: Sequence[str]) -> int:
        """Run ``mbrl train <name> ARGV``; returns the exit code."""
        if self.cli is None:
            raise ValueError(f"{self.name} has no `mbrl train` command of its own.")
        return int(importlib.import_module(self.cli).cli_main(list(argv)) or 0)


#: name -> :class:`Algorithm`, in the order the CLI and the sweep list them.
ALGORITHMS: dict[str, Algorithm] = {
    "pets": Algorithm("pets", "torchrl_mbrl.pets", "PETS", "PETSConfig", "episodes",
                      "planned_episode", cli="torchrl_mbrl.pets"),
    "pilco": Algorithm("pilco", "torchrl_mbrl.pilco.trainer", "PILCO", "PILCOConfig",
                       "trials", "trial", cli="torchrl_mbrl.pilco.trainer"),
    "mbpo": Algorithm("mbpo", "sb3_mbrl.mbpo", "MBPO", "MBPOConfig", "steps", "env_steps",
                      cli="sb3_mbrl.mbpo", sb3=True),
    "sac": Algorithm("sac", "sb3_mbrl.mbpo", "MBPO", "MBPOConfig", "steps", "env_steps",
                     overrides=(("model_based", False),), sb3=True),
}


def get(name: str) -> Algorithm:
    """The registered algorithm ``name``; ``ValueError`` listing the names otherwise."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}.")
    return ALGORITHMS[name]


def train_commands() -> dict[str, Algorithm]:
    """The algorithms with an ``mbrl train <name>`` command of their own."""
    return {name: algo for name, algo in ALGORITHMS.items() if algo.cli is not None}
