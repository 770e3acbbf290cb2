"""Moved to :mod:`sb3_mbrl.critic_value`; this import path keeps working."""

from sb3_mbrl.critic_value import SACStateValue

__all__ = ["SACStateValue"]
