"""PILCO: GP dynamics with analytic moment matching and gradient-based policy search."""

from torchrl_mbrl.pilco.controllers import CachesWeights, LinearController, RBFController, Squash
from torchrl_mbrl.pilco.cost import SaturatingCost, cartpole_tip_cost, pendulum_tip_cost
from torchrl_mbrl.pilco.gp import GPDynamics
from torchrl_mbrl.pilco.propagation import (
    augment_angles,
    augmented_input_indices,
    propagate,
    trig_moments,
)
from torchrl_mbrl.pilco.setups import PendulumSwingUp, PILCOSetup, get_setup, register_setup
from torchrl_mbrl.pilco.trainer import PILCO, PILCOConfig

__all__ = [
    "PILCO",
    "CachesWeights",
    "GPDynamics",
    "LinearController",
    "PILCOConfig",
    "PILCOSetup",
    "PendulumSwingUp",
    "RBFController",
    "SaturatingCost",
    "Squash",
    "augment_angles",
    "augmented_input_indices",
    "cartpole_tip_cost",
    "get_setup",
    "pendulum_tip_cost",
    "propagate",
    "register_setup",
    "trig_moments",
]
