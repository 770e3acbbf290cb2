"""Moved to :mod:`torchrl_mbrl.runs.run_dir`; this import path keeps working."""

from torchrl_mbrl.runs.run_dir import *  # noqa: F403
from torchrl_mbrl.runs.run_dir import __all__  # noqa: F401
