"""MBPO's schedules: the branch length by epoch, and the small-data rule (see :class:`MBPO`)."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sb3_mbrl.mbpo.config import MBPOConfig

__all__ = [
    "FIT_ROWS_PER_EPOCH",
    "FULL_UPDATE_RATIO_ROWS",
    "MIN_FIT_STEPS",
    "ROLLOUTS_PER_REAL_ROW",
    "ScheduleMixin",
    "check_schedule",
    "fit_epochs",
    "model_pool_capacity",
    "rollout_batch_size",
    "rollout_length",
    "sac_gradient_steps",
]

#: Small-data rules (see the class docstring): below these many real transitions per unit the
#: model fit and the rollout batch are scaled down; above them the configured values hold.
FIT_ROWS_PER_EPOCH = 10
ROLLOUTS_PER_REAL_ROW = 20
MIN_FIT_STEPS = 100
FULL_UPDATE_RATIO_ROWS = 5000


def check_schedule(schedule: Sequence[int] | int) -> tuple[int, int, int, int]:
    """
    The rollout schedule as ``(min_epoch, max_epoch, min_length, max_length)``.

    :param schedule: That 4-tuple, or one branch length (an int or a 1-tuple)
    :return: The 4-tuple (a fixed length ``k`` is ``(0, 1, k, k)``)
    :raises ValueError: A malformed schedule

    Examples:
        >>> check_schedule(3), check_schedule((20, 150, 1, 15))
        ((0, 1, 3, 3), (20, 150, 1, 15))
    """
    if isinstance(schedule, numbers.Integral):
        schedule = (int(schedule),)
    schedule = tuple(int(v) for v in schedule)
    if len(schedule) == 1:
        schedule = (0, 1, schedule[0], schedule[0])
    if len(schedule) != 4:
        raise ValueError(
            "rollout_schedule must be (min_epoch, max_epoch, min_length, max_length) or an int, "
            f"got {schedule}."
        )
    min_epoch, max_epoch, min_len, max_len = schedule
    if min_len < 1 or max_len < min_len or max_epoch < min_epoch:
        raise ValueError(
            "rollout_schedule needs 1 <= min_length <= max_length and min_epoch <= max_epoch, "
            f"got {schedule}."
        )
    return schedule  # type: ignore[return-value]


def rollout_length(schedule: Sequence[int] | int, epoch: int) -> int:
    """
    Branch length at ``epoch``: ``min_length`` up to ``min_epoch``, rising linearly to
    ``max_length`` at ``max_epoch``, then held.

    Examples:
        >>> [rollout_length((20, 150, 1, 15), e) for e in (0, 20, 85, 150, 200)]
        [1, 1, 8, 15, 15]
    """
    min_epoch, max_epoch, min_len, max_len = check_schedule(schedule)
    if epoch <= min_epoch or max_epoch <= min_epoch:
        return int(min_len if epoch <= min_epoch else max_len)
    frac = min(1.0, (epoch - min_epoch) / (max_epoch - min_epoch))
    return int(min_len + frac * (max_len - min_len))


def rollout_batch_size(config: MBPOConfig, num_real: int) -> int:
    """Branches per rollout with ``num_real`` real transitions (the small-data rule)."""
    if not config.small_data_scaling:
        return int(config.rollout_batch_size)
    return max(1, min(int(config.rollout_batch_size), ROLLOUTS_PER_REAL_ROW * int(num_real)))


def sac_gradient_steps(
    config: MBPOConfig, gradient_steps: int, num_real: int, configured: int
) -> int:
    """SAC updates of a round of ``gradient_steps`` with ``num_real`` real transitions (the
    small-data rule; ``configured``, the agent's ``gradient_steps``, left alone when <= 0)."""
    if not config.small_data_scaling or configured <= 0:  # -1: as many as env steps
        return gradient_steps
    frac = min(1.0, int(num_real) / FULL_UPDATE_RATIO_ROWS)
    return max(1, round(gradient_steps * frac))


def fit_epochs(config: MBPOConfig, num_real: int, trainer: Any) -> int | None:
    """Epoch cap of a refit on ``num_real`` transitions by ``trainer`` (the model's
    :class:`~torchrl_mbrl.models.EnsembleTrainer`; ``None``: the trainer's own cap)."""
    if not config.small_data_scaling or "max_epochs" in config.model_fit_kwargs:
        return None
    cap = getattr(trainer, "max_epochs", None)
    if cap is None:
        return None
    num_train = max(1, int(num_real * (1.0 - getattr(trainer, "holdout_ratio", 0.2))))
    steps_per_epoch = math.ceil(num_train / max(1, getattr(trainer, "batch_size", 256)))
    floor = math.ceil(MIN_FIT_STEPS / steps_per_epoch)
    return int(min(cap, max(floor, int(num_real) // FIT_ROWS_PER_EPOCH)))


def model_pool_capacity(config: MBPOConfig, length: int, num_real: int) -> int:
    """Rows the model pool holds: ``model_retain_epochs`` epochs of rollouts of ``length``."""
    rollouts_per_epoch = max(1, int(config.epoch_length) // int(config.model_train_freq))
    batch = rollout_batch_size(config, num_real)
    return int(config.model_retain_epochs) * rollouts_per_epoch * batch * length


class ScheduleMixin:
    """The schedule of :class:`~sb3_mbrl.MBPO` at its current step and data (the functions
    above, read from its config)."""

    @property
    def epoch(self) -> int:
        """MBPO epoch of the current step: ``num_timesteps // epoch_length``."""
        return int(self.num_timesteps // int(self.config.epoch_length))

    @property
    def rollout_length(self) -> int:
        """Branch length at the current epoch (the global schedule)."""
        return rollout_length(self.config.rollout_schedule, self.epoch)

    def effective_rollout_batch_size(self, num_real: int) -> int:
        """Branches per rollout with ``num_real`` real transitions (the small-data rule)."""
        return rollout_batch_size(self.config, num_real)

    def effective_gradient_steps(self, gradient_steps: int, num_real: int) -> int:
        """SAC updates per round with ``num_real`` real transitions (the small-data rule)."""
        return sac_gradient_steps(
            self.config, gradient_steps, num_real, self.gradient_steps
        )

    def effective_fit_epochs(self, num_real: int) -> int | None:
        """Epoch cap of a refit on ``num_real`` transitions (``None``: the trainer's own)."""
        trainer = getattr(self.dynamics_model, "trainer", None)
        return fit_epochs(self.config, num_real, trainer)

    def _model_pool_capacity(self, length: int, num_real: int) -> int:
        return model_pool_capacity(self.config, length, num_real)
