"""PETS: the trainer (collect -> fit -> plan), its config, learned terminal values and CLI.

PETS (Chua et al., 2018) = a probabilistic ensemble (:class:`~torchrl_mbrl.models.DynamicsModel`)
+ trajectory sampling (:class:`~torchrl_mbrl.envs.ModelEnv`) + CEM
(:class:`~torchrl_mbrl.planners.PETSPlanner`) + receding-horizon control. The reward and
termination are the task's known functions (:func:`~torchrl_mbrl.envs.get_task`); the
ensemble learns only the dynamics. :class:`PETSConfig` holds every setting of a run.

Modules: :mod:`~torchrl_mbrl.pets.config` (the settings, presets and random streams),
:mod:`~torchrl_mbrl.pets.loop` (the :class:`PETS` trainer), :mod:`~torchrl_mbrl.pets.persistence`
(its checkpoint), :mod:`~torchrl_mbrl.pets.episode_lenses` (the lens keys of its rows),
:mod:`~torchrl_mbrl.pets.terminal_value` (learned terminal values, an extension, on the
shared model pool and branch rollout) and :mod:`~torchrl_mbrl.pets.cli` (``mbrl train pets``).
"""

from torchrl_mbrl.pets.cli import cli_main
from torchrl_mbrl.pets.config import DEFAULT_ENV, SEED_STREAMS, PETSConfig, ValueConfig
from torchrl_mbrl.pets.loop import PETS
from torchrl_mbrl.pets.terminal_value import (
    SACValueLearner,
    TDValueLearner,
    ValueLearner,
    make_value_learner,
)

__all__ = [
    "DEFAULT_ENV",
    "PETS",
    "SEED_STREAMS",
    "PETSConfig",
    "SACValueLearner",
    "TDValueLearner",
    "ValueConfig",
    "ValueLearner",
    "cli_main",
    "make_value_learner",
]
