"""Run directories: the logger (CSV/JSON/PNG/progress bar), the run-directory mixin and the
``mbrl train`` front-end that every algorithm shares."""

from torchrl_mbrl.runs.run_dir import RunDirMixin, RunLogger, default_run_dir, train_cli

__all__ = ["RunDirMixin", "RunLogger", "default_run_dir", "train_cli"]
