"""Moved to :mod:`torchrl_mbrl.pets.terminal_value`; this import path keeps working."""

from torchrl_mbrl.pets.config import ValueConfig
from torchrl_mbrl.pets.terminal_value import (
    SACValueLearner,
    TDValueLearner,
    ValueLearner,
    make_value_learner,
)

__all__ = ["SACValueLearner", "TDValueLearner", "ValueConfig", "ValueLearner", "make_value_learner"]
