"""Runs: the run directory and its logger (CSV/JSON/PNG/progress), the agent protocol and the
``mbrl train ALGO`` driver that every algorithm shares."""

from torchrl_mbrl.runs.agent import Agent, missing_members, require_agent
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
    "RunDirMixin",
    "RunLogger",
    "default_run_dir",
    "missing_members",
    "plot_learning_curve",
    "require_agent",
    "save_figure",
    "train_cli",
]
