"""Learned world models: probabilistic deep ensembles, their training, dynamics and metrics."""

from torchrl_mbrl.models.dynamics import PROPAGATIONS, DynamicsModel, DynamicsPrediction
from torchrl_mbrl.models.ensemble import EnsembleLinear, EnsemblePrediction, GaussianEnsemble
from torchrl_mbrl.models.training import EnsembleTrainer, FitReport

__all__ = [
    "PROPAGATIONS",
    "DynamicsModel",
    "DynamicsPrediction",
    "EnsembleLinear",
    "EnsemblePrediction",
    "EnsembleTrainer",
    "FitReport",
    "GaussianEnsemble",
]
