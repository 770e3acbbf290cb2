"""Moved to :mod:`torchrl_mbrl._common.config`; this import path keeps working."""

from torchrl_mbrl._common.config import *  # noqa: F403
from torchrl_mbrl._common.config import __all__  # noqa: F401
