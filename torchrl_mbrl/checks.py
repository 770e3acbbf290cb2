"""Moved to :mod:`torchrl_mbrl._common.nonfinite`; this import path keeps working."""

from torchrl_mbrl._common.nonfinite import *  # noqa: F403
from torchrl_mbrl._common.nonfinite import __all__  # noqa: F401
