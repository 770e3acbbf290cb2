"""Learned world models: probabilistic deep ensembles, their training, dynamics and metrics.

Names are imported on first use (PEP 562); none of them imports torchrl or tensordict
(:meth:`DynamicsModel.as_tensordict_module` imports tensordict when called).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from torchrl_mbrl._common.lazy import lazy_exports

if TYPE_CHECKING:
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

_EXPORTS = {
    "PROPAGATIONS": "torchrl_mbrl.models.dynamics",
    "DynamicsModel": "torchrl_mbrl.models.dynamics",
    "DynamicsPrediction": "torchrl_mbrl.models.dynamics",
    "EnsembleConfig": "torchrl_mbrl.models.config",
    "EnsembleLinear": "torchrl_mbrl.models.ensemble",
    "EnsemblePrediction": "torchrl_mbrl.models.ensemble",
    "EnsembleTrainer": "torchrl_mbrl.models.training",
    "FitReport": "torchrl_mbrl.models.training",
    "GaussianEnsemble": "torchrl_mbrl.models.ensemble",
    "OpenLoopError": "torchrl_mbrl.models.metrics",
    "TerminationModel": "torchrl_mbrl.models.termination",
    "TerminationReport": "torchrl_mbrl.models.termination",
    "calibration": "torchrl_mbrl.models.metrics",
    "evaluate_dynamics": "torchrl_mbrl.models.metrics",
    "gaussian_nll": "torchrl_mbrl.models.metrics",
    "mixture_nll": "torchrl_mbrl.models.metrics",
    "open_loop_error": "torchrl_mbrl.models.metrics",
}
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())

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
