"""Moved to :mod:`torchrl_mbrl.diagnostics.lenses`; this import path keeps working."""

from torchrl_mbrl.diagnostics.lenses import *  # noqa: F403
from torchrl_mbrl.diagnostics.lenses import __all__  # noqa: F401
