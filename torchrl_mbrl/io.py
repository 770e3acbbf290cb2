"""Moved to :mod:`torchrl_mbrl._common.serialization`; this import path keeps working."""

from torchrl_mbrl._common.serialization import *  # noqa: F403
from torchrl_mbrl._common.serialization import __all__  # noqa: F401
