"""Runs: the run directory and its logger (CSV/JSON/PNG/progress), the agent protocol, the one
persistence path (declared checkpoint state) and the ``mbrl train ALGO`` driver that every
algorithm shares."""

from torchrl_mbrl.runs.agent import Agent, missing_members, require_agent
from torchrl_mbrl.runs.persistence import (
    CheckpointMixin,
    generator_state,
    gym_rng_state,
    module_state,
    set_generator_state,
    set_gym_rng_state,
)
from torchrl_mbrl.runs.run_dir import (
    RunDirMixin,
    RunLogger,
    default_run_dir,
    plot_learning_curve,
    save_figure,
    train_cli,
)

__all__ = [
    "Agent",
    "CheckpointMixin",
    "RunDirMixin",
    "RunLogger",
    "default_run_dir",
    "generator_state",
    "gym_rng_state",
    "missing_members",
    "module_state",
    "plot_learning_curve",
    "require_agent",
    "save_figure",
    "set_generator_state",
    "set_gym_rng_state",
    "train_cli",
]
