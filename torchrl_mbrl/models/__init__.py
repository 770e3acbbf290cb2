"""Learned world models: probabilistic deep ensembles, their training, dynamics and metrics."""

from torchrl_mbrl.models.config import EnsembleConfig
from torchrl_mbrl.models.dynamics import PROPAGATIONS, DynamicsModel, DynamicsPrediction
from torchrl_mbrl.models.ensemble import EnsembleLinear, EnsemblePrediction, GaussianEnsemble
from torchrl_mbrl.models.metrics import (
    OpenLoopError,
    calibration,
    evaluate_dynamics,
    gaussian_nll,
    mixture_nll,
    open_loop_error,
)
from torchrl_mbrl.models.termination import TerminationModel, TerminationReport
from torchrl_mbrl.models.training import EnsembleTrainer, FitReport

__all__ = [
    "PROPAGATIONS",
    "DynamicsModel",
    "DynamicsPrediction",
    "EnsembleConfig",
    "EnsembleLinear",
    "EnsemblePrediction",
    "EnsembleTrainer",
    "FitReport",
    "GaussianEnsemble",
    "OpenLoopError",
    "TerminationModel",
    "TerminationReport",
    "calibration",
    "evaluate_dynamics",
    "gaussian_nll",
    "mixture_nll",
    "open_loop_error",
]
