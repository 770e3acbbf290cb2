"""PILCO's settings: :class:`PILCOConfig` (every default, the presets), its seed streams and
default env."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from torchrl_mbrl._common.config import Config, option
from torchrl_mbrl.envs.cartpole_swingup import DEFAULT_ENV

__all__ = ["DEFAULT_ENV", "SEED_STREAMS", "PILCOConfig"]

# DEFAULT_ENV (the env ``mbrl train pilco`` trains on without ``--env``) is the swing-up's
# torchrl_mbrl.envs.cartpole_swingup.DEFAULT_ENV, re-exported here
#: The run's independent random streams (spawn_seeds order: append new names at the end).
SEED_STREAMS = ("env", "action_space", "random_actions", "controller", "gp", "restarts")


@dataclasses.dataclass
class PILCOConfig(Config):
    """Every setting of a PILCO run, with its default (the ``mbrl train pilco`` flags alike).

    ``PILCO(env_id)`` uses :meth:`for_env`: the preset of the id when it has one (below),
    else these defaults. Keyword overrides of :class:`PILCO` and the CLI flags replace single
    fields.

    Examples:
        >>> PILCOConfig.for_env("mbrl/CartPoleSwingUp-v0").opt_iters  # the preset
        50
        >>> PILCOConfig().replace(num_basis=10, controller="linear").num_basis
        10
    """

    algo: ClassVar[str] = "pilco"
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        # examples/benchmarks/results/pilco_swingup.md, on the spawn_seeds streams
        # (2026-12-15): 50 L-BFGS iterations per trial (<= 62 evaluations of J) and two random
        # rollouts solved the swing-up at trials 5 / 6 / 5 on seeds 0 / 1 / 2; with one random
        # rollout, seed 0 failed within 10 trials (its rollout barely moved the pole) and
        # seeds 1 / 2 needed 7 / 6 trials.
        "mbrl/CartPoleSwingUp-v0": {"opt_iters": 50, "num_random_rollouts": 2},
        # Same file: 30 iterations per trial solved the Pendulum swing-up by trial 4-5
        # in 3 of 3 seeds (returns -357 to -347 at the first success; random: -695).
        "Pendulum-v1": {"opt_iters": 30},
    }

    trials: int = option(10, help="policy-search trials of a run (after the random rollouts)")
    controller: str = option(
        "rbf",
        help="'rbf' (RBFController) or 'linear' (LinearController); a controller module "
        "passed as PILCO(controller=module) is recorded here by its class name",
    )
    num_basis: int = option(50, help="RBF basis functions")
    squash: Literal["sin3", "sin", "none"] = option(
        "sin3", help="squashing of the controller output to the action bounds"
    )
    horizon: int | None = option(None, help="planning horizon in steps (none: the episode)")
    num_random_rollouts: int = option(
        1, help="rollouts with uniform random actions before trial 1", flag="--random-rollouts"
    )
    optimizer: Literal["lbfgs", "adam"] = option("lbfgs", help="policy optimiser")
    opt_iters: int = option(100, help="L-BFGS iterations or Adam steps per trial")
    opt_restarts: int = option(
        0, help="extra optimisations from perturbed parameters per trial (best kept)"
    )
    lr: float = option(0.01, help="Adam's learning rate (L-BFGS uses a line search)")
    max_inducing: int | None = option(
        300, help="the GP goes sparse (FITC) above this many points (none: always full)"
    )
    gp_kwargs: dict = option(
        default_factory=dict, help="more keyword arguments of GPDynamics", cli=False
    )
    stop_on_success: bool = option(False, help="end the run at the first successful trial")
    on_nonfinite: Literal["raise", "drop"] = option(
        "raise", help="a NaN/inf real step: raise, or drop it and end the rollout there"
    )
    progress: bool = option(True, help="show a progress bar")
