"""Planners: PETS's MPC planner (a torchrl ``MPCPlannerBase``), CEM/iCEM objects, particle
objectives and the one particle rollout."""

from torchrl_mbrl.planners.config import PlannerConfig
from torchrl_mbrl.planners.objectives import OBJECTIVES, ParticleObjective, sanitize_scores
from torchrl_mbrl.planners.optimizers import (
    OPTIMIZERS,
    CEMOptimizer,
    ICEMOptimizer,
    OptimResult,
    TrajectoryOptimizer,
    colored_noise,
    make_optimizer,
    truncated_normal,
)
from torchrl_mbrl.planners.pets_planner import (
    ON_NONFINITE,
    PROPAGATIONS,
    PETSPlanner,
    PlanEvaluation,
)
from torchrl_mbrl.planners.rollout import ParticleRollout, ParticleRolloutResult

__all__ = [
    "OBJECTIVES",
    "ON_NONFINITE",
    "OPTIMIZERS",
    "PROPAGATIONS",
    "CEMOptimizer",
    "ICEMOptimizer",
    "OptimResult",
    "PETSPlanner",
    "ParticleObjective",
    "ParticleRollout",
    "ParticleRolloutResult",
    "PlanEvaluation",
    "PlannerConfig",
    "TrajectoryOptimizer",
    "colored_noise",
    "make_optimizer",
    "sanitize_scores",
    "truncated_normal",
]
