"""The settings of a PETS run: :class:`PETSConfig` (with its presets), the learned terminal
value's :class:`ValueConfig`, the run's random streams and the CLI's default env."""

from __future__ import annotations

import dataclasses
from typing import Any, ClassVar, Literal

from torchrl_mbrl._common.config import Config, option
from torchrl_mbrl.envs.cartpole_swingup import DEFAULT_ENV
from torchrl_mbrl.models.config import EnsembleConfig
from torchrl_mbrl.planners import PlannerConfig

__all__ = ["DEFAULT_ENV", "SEED_STREAMS", "PETSConfig", "ValueConfig"]

# DEFAULT_ENV (``mbrl train pets``'s env without ``--env``) is the swing-up's
# torchrl_mbrl.envs.cartpole_swingup.DEFAULT_ENV, re-exported here

#: The random streams of a run, each seeded from ``spawn_seeds(seed, SEED_STREAMS)`` (new
#: streams are appended, so the others keep their seeds). ``"lenses"`` is the lens
#: diagnostics' own stream: computing them draws nothing from the run's streams; ``"value"``
#: is the learned terminal value's (:mod:`torchrl_mbrl.pets.terminal_value`).
SEED_STREAMS = ("env", "model", "model_env", "planner", "random_actions", "lenses", "value")


@dataclasses.dataclass
class ValueConfig(Config):
    """Settings of the learned terminal value (:mod:`torchrl_mbrl.pets.terminal_value`), a
    sub-config of :class:`PETSConfig`. Off by default (``terminal_value="none"``: baseline
    PETS, undiscounted, no value).

    The defaults bootstrap faster than SAC's usual ones (Polyak 0.05, not 0.005; 10 gradient
    steps per transition; 64 x 64 networks, the size MBPO's InvertedPendulum preset uses):
    measured on InvertedPendulum-v5 (seed 0, 2026-12-21), a SAC critic at Polyak 0.005 had a
    mean Q of 14.5 after 2,140 steps, while the values of the states it saw are 50-100 at
    gamma 0.99; each target network update carries the value about one step further.

    Examples:
        >>> cfg = ValueConfig().replace(terminal_value="sac", value_utd=2)
        >>> cfg.terminal_value, cfg.value_discount, cfg.value_hidden_sizes
        ('sac', 0.99, (64, 64))
    """

    terminal_value: Literal["none", "sac", "td"] = option(
        "none", help="an extension of PETS: learn a terminal value while collecting and add "
                     "discount**H * V(s_H) to each particle's return (none: baseline PETS)",
    )
    value_discount: float = option(
        0.99, help="gamma of the learned value, also the planner's discount when it is on"
    )
    value_hidden_sizes: tuple[int, ...] = option(
        (64, 64), help="hidden layers of the value's networks (actor and critics)"
    )
    value_lr: float = option(3e-4, help="Adam learning rate of the value's networks")
    value_batch_size: int = option(256, help="transitions per value gradient step")
    value_utd: int = option(
        10, help="value gradient steps per real transition (the random episodes' are taken "
                "before the first planned step)",
    )
    value_lambda: float = option(
        1.0, help="td only: lambda of the TD(lambda) targets along the stored episodes (1: the "
                  "discounted return to the episode's end, bootstrapped only at a truncation; "
                  "0: TD(0))",
    )
    value_tau: float = option(
        0.05, help="Polyak rate of the value's target networks (faster than SAC's usual "
                   "0.005: a value learned within a few episodes must bootstrap quickly)",
    )
    value_branches: int = option(
        0, help="sac only: model branches per stored real transition, started from real "
                "states with the actor's actions under the PETS ensemble (as MBPO does; 0: "
                "learn from the real transitions only)",
    )
    value_branch_length: int = option(1, help="steps of each model branch")
    value_real_ratio: float = option(
        0.05, help="share of each value batch drawn from the real transitions when "
                   "value_branches > 0 (the rest from the model branches; MBPO's 0.05)",
    )
    value_branch_capacity: int = option(
        100_000, help="model transitions kept for the value (the newest; older ones drop out)"
    )
    value_clip: bool = option(
        True, help="clip each bootstrapped value in the learning targets to the range the "
                   "stored rewards allow, [min(0, min r), max(0, max r)] / (1 - gamma) (for "
                   "sac widened by the batch's entropy bonus): a bootstrap at a state the "
                   "value never saw (the last one of a truncated episode) cannot carry the "
                   "targets out of range",
    )

    def __post_init__(self) -> None:
        if self.terminal_value not in ("none", "sac", "td"):
            raise ValueError(
                f"terminal_value must be 'none', 'sac' or 'td', got {self.terminal_value!r}."
            )
        if not (0.0 < self.value_discount < 1.0):
            raise ValueError(
                f"value_discount must be in (0, 1) (a learned value needs gamma < 1), got "
                f"{self.value_discount}."
            )
        if self.value_utd < 0 or self.value_batch_size < 1:
            raise ValueError("value_utd must be >= 0 and value_batch_size >= 1.")
        if not (0.0 <= self.value_lambda <= 1.0):
            raise ValueError(f"value_lambda must be in [0, 1], got {self.value_lambda}.")
        if not (0.0 < self.value_tau <= 1.0):
            raise ValueError(f"value_tau must be in (0, 1], got {self.value_tau}.")
        if self.value_branches < 0 or self.value_branch_length < 1:
            raise ValueError("value_branches must be >= 0 and value_branch_length >= 1.")
        if self.value_branches and self.terminal_value == "td":
            raise ValueError(
                "value_branches needs terminal_value='sac': model branches are rolled out with "
                "the actor's actions, and the TD learner has no actor (it learns the value of "
                "the data's own behaviour)."
            )
        if not (0.0 < self.value_real_ratio <= 1.0):
            raise ValueError(f"value_real_ratio must be in (0, 1], got {self.value_real_ratio}.")
        if self.value_branch_capacity < 1:
            raise ValueError("value_branch_capacity must be >= 1.")

    @property
    def enabled(self) -> bool:
        """Whether a terminal value is learned (``terminal_value != "none"``)."""
        return self.terminal_value != "none"


@dataclasses.dataclass
class PETSConfig(Config):
    """Every setting of a PETS run: the planner, the ensemble and the loop.

    The defaults are the PETS paper's reference setting (7 x 4 x 200 ensemble with 5 elites;
    horizon 15, 5 CEM iterations, 350 candidates, top 35, 20 particles, TS∞), declared once
    in :class:`~torchrl_mbrl.planners.PlannerConfig` and
    :class:`~torchrl_mbrl.models.EnsembleConfig`. :attr:`presets` holds, per env id, settings
    that learn the task in minutes on 2 CPU cores; ``PETS(env_id)`` and ``mbrl train pets
    --env env_id`` both start from :meth:`for_env` (the preset when there is one). Every
    field is a flag of ``mbrl train pets`` (``--horizon``, ``--top-candidates``,
    ``--ensemble-size``, ``--elites``, ``--episodes``, ...).

    Examples:
        >>> cfg = PETSConfig.for_env("Pendulum-v1")
        >>> cfg.planner.planning_horizon, cfg.model.hidden_sizes, cfg.episodes
        (25, (200, 200), 10)
        >>> PETSConfig().planner.num_candidates  # no preset: the paper's setting
        350
        >>> cfg.replace(top_k=5, episodes=3).flat()["top_k"]
        5
    """

    planner: PlannerConfig = option(default_factory=PlannerConfig, help="planner")
    model: EnsembleConfig = option(default_factory=EnsembleConfig, help="ensemble")
    value: ValueConfig = option(
        default_factory=ValueConfig, help="learned terminal value (an extension; off by default)"
    )
    episodes: int = option(
        10, help="planned episodes of a run (after the random ones): learn()'s budget"
    )
    initial_episodes: int = option(1, help="random-action episodes before the first fit")
    initial_steps: int = option(
        0, help="keep running random episodes until there are this many transitions"
    )
    retrain_every: int = option(1, help="planned episodes between retrains")
    retrain_every_steps: int | None = option(
        None, help="also retrain every that many transitions, mid-episode included"
    )
    max_episode_steps: int | None = option(
        None, help="cap on episode length (None: the env's time limit)"
    )
    checkpoint_every: int = option(
        1, help="with a run directory, checkpoint every that many episodes (0: only at the "
                "end of learn)",
    )
    on_nonfinite: Literal["raise", "drop"] = option(
        "raise", help="a real transition with NaN/inf: stop with an error, or drop it"
    )
    progress: bool = option(True, help="show a progress bar over env steps")
    lenses: bool = option(
        True, help="log the three lenses (fidelity/*, uncertainty/*, decision/* keys) for every "
                   "planned episode; they draw from their own random stream, so the run is the "
                   "same with or without them",
    )

    algo: ClassVar[str] = "pets"
    # Settings that learn each task in a few minutes on 2 CPU cores, each with the
    # measurement behind it.
    presets: ClassVar[dict[str, dict[str, Any]]] = {
        "mbrl/CartPoleSwingUp-v0": dict(
            # 3 hidden layers, not 2: measured (2026-12-14, 1 thread, shared 2-core EPYC)
            # success within 10 planned episodes on seeds 0/1/2 (first at episodes 9/9/8;
            # ~100-107 s CPU per run), vs seed 0 without success (return 26.1 at episode 10)
            # with (200, 200). A 4x planning budget (200 candidates, 10 particles) with
            # (200, 200) was no better on seed 0 (10.8 at episode 5) and ~1.7x the CPU time.
            num_members=5, num_elites=5, hidden_sizes=(200, 200, 200), planning_horizon=15,
            optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
            # with a few hundred rows the default early stopping (20 % holdout, patience 10)
            # stops while the model still improves near upright; measured on seed 0:
            # returns 26.1 vs 10.7 at episode 10
            holdout_ratio=0.1, patience=25, max_epochs=600,
        ),
        "Pendulum-v1": dict(
            # horizon 25, not 15: measured (2026-12-14, 1 thread) mean return over episodes
            # 6-10 of -188.6 / -119.6 / -193.2 on seeds 0/1/2 vs -197.8 / -123.2 / -200.6
            # at 15 (the swing-ups from near the bottom gain most); 1.7x the model rows per
            # action
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=25,
            optim_steps=4, num_candidates=100, top_k=10, num_particles=5, episodes=10,
        ),
        "InvertedPendulum-v5": dict(
            # measured (examples/benchmarks/results/pets_returns.md, 2026-12-14, seed 0):
            # planned returns 79, 61, 74, 69, 66 -- far above random (~5), short of 1000 (a
            # planning limit of the constant alive reward, see there); 100 random steps
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=15,
            optim_steps=3, num_candidates=100, top_k=10, num_particles=5, episodes=5,
            initial_steps=100,
        ),
        "Reacher-v5": dict(
            # the setting of examples/pets_reacher.py before issue 12 (50-step episodes, two
            # random ones); no recorded measurement of its returns yet
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=10,
            optim_steps=4, num_candidates=150, top_k=15, num_particles=5, initial_episodes=2,
            episodes=8,
        ),
        "FetchReachDense-v4": dict(
            # the setting of examples/pets_fetch_reach.py before issue 12 (50-step episodes,
            # two random ones); no recorded measurement of its returns yet
            num_members=5, num_elites=5, hidden_sizes=(200, 200), planning_horizon=10,
            optim_steps=3, num_candidates=100, top_k=10, num_particles=4, initial_episodes=2,
            episodes=5,
        ),
    }

    def __post_init__(self) -> None:
        if self.initial_episodes < 1:
            raise ValueError("initial_episodes must be >= 1 (the model needs data to fit).")
        if self.retrain_every < 1:
            raise ValueError(f"retrain_every must be >= 1 episode, got {self.retrain_every}.")
        if self.retrain_every_steps is not None and self.retrain_every_steps < 1:
            raise ValueError(
                f"retrain_every_steps must be >= 1 (or None), got {self.retrain_every_steps}."
            )
        if self.checkpoint_every < 0:
            raise ValueError(
                f"checkpoint_every must be >= 0 (0: never), got {self.checkpoint_every}."
            )
        if self.episodes < 0:
            raise ValueError(f"episodes must be >= 0, got {self.episodes}.")
        if self.on_nonfinite not in ("raise", "drop"):
            raise ValueError(
                f"on_nonfinite must be 'raise' or 'drop', got {self.on_nonfinite!r}."
            )

