"""Moved to :mod:`torchrl_mbrl._common.lazy`; this import path keeps working."""

from torchrl_mbrl._common.lazy import *  # noqa: F403
from torchrl_mbrl._common.lazy import __all__  # noqa: F401
