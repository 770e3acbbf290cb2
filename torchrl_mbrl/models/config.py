"""The ensemble's config, shared by PETS and MBPO (one declaration of each option and flag)."""

from __future__ import annotations

import dataclasses
from typing import Any

from torchrl_mbrl._common.config import Config, option

__all__ = ["EnsembleConfig"]


@dataclasses.dataclass
class EnsembleConfig(Config):
    """The probabilistic ensemble of a :class:`~torchrl_mbrl.models.DynamicsModel` and its fit.

    The defaults are the PETS and MBPO papers' (both: 7 members, 5 elites, 4 x 200 hidden
    layers); ``DynamicsModel``'s own defaults read them from here. Flags: ``--ensemble-size``,
    ``--elites``, ``--hidden``, ``--max-epochs``, ``--patience``, ``--holdout-ratio``,
    ``--eval-every``.

    Examples:
        >>> cfg = EnsembleConfig().replace(num_members=3, max_epochs=5)
        >>> cfg.model_kwargs()
        {'num_members': 3, 'num_elites': 3, 'hidden_sizes': (200, 200, 200, 200), \
'trainer_kwargs': {'max_epochs': 5}}
    """

    num_members: int = option(7, flag="--ensemble-size", help="ensemble members")
    num_elites: int = option(
        5, flag="--elites",
        help="elite members (best holdout NLL) used for prediction and rollouts; capped at "
             "the ensemble size",
    )
    hidden_sizes: tuple[int, ...] = option(
        (200, 200, 200, 200), flag="--hidden", help="hidden layer widths of each member"
    )
    max_epochs: int | None = option(
        None, help="cap on training epochs per fit (None: the trainer's default)"
    )
    patience: int | None = option(
        None, help="early-stopping patience in epochs (None: the trainer's default)"
    )
    holdout_ratio: float | None = option(
        None, help="share of the data held out for early stopping and elites (None: default)"
    )
    eval_every: int | None = option(
        None,
        help="check the holdout every this many optimiser steps, patience counted in checks "
        "(None: once per epoch)",
    )
    trainer_kwargs: dict[str, Any] = option(
        default_factory=dict, cli=False,
        help="any other EnsembleTrainer keyword (lr, batch_size, min_steps, ...)",
    )

    def model_kwargs(self) -> dict[str, Any]:
        """Keyword arguments of :class:`~torchrl_mbrl.models.DynamicsModel` (``num_members``,
        ``num_elites``, ``hidden_sizes``, ``trainer_kwargs``)."""
        trainer = dict(self.trainer_kwargs)
        for name in ("max_epochs", "patience", "holdout_ratio", "eval_every"):
            if getattr(self, name) is not None:
                trainer[name] = getattr(self, name)
        return {
            "num_members": self.num_members,
            "num_elites": min(self.num_elites, self.num_members),
            "hidden_sizes": tuple(self.hidden_sizes),
            "trainer_kwargs": trainer,
        }
