"""The reference text's three lenses on a world model, as one set of row keys for every run.

A world model is judged through three separate lenses, and a run logs each under its own
prefix at every retrain (PETS, MBPO) or trial (PILCO):

- **fidelity** (``fidelity/*``): how accurate the predictive distribution is, on held-out
  real data and on the *fresh* transitions collected since the last fit (the distribution
  the agent actually deploys on), one step ahead and open-loop along the executed trajectory.
- **uncertainty** (``uncertainty/*``): whether the predicted spread means something on the
  fresh data: coverage of central intervals, calibration error, sharpness, and whether the
  spread ranks the realised errors.
- **decision** (``decision/*``): whether model plus decision rule gave good actions: the
  *exploitation gap* (how much better the model said the executed behaviour would be than
  it turned out) and the share of planned or branched states off the training support.

The lenses can disagree, which is the point: a model can be accurate on average (low
``fidelity/fresh_mse``) while the optimiser exploits its errors (large
``decision/exploitation_gap``), or keep its MSE while its coverage falls (overconfidence).

Sign conventions: ``decision/exploitation_gap = decision/predicted_return -
decision/realised_return``; positive means the model was optimistic about what was executed.
PILCO's costs enter as returns ``-cost``, so its gap is ``realised_cost - predicted_cost``.

One orchestration builds the row for all three algorithms: :func:`lens_row` takes the
algorithm's pieces (the model's :class:`FreshPrediction` of the fresh transitions, the
open-loop RMSEs of the executed trajectory, a :class:`DecisionEvidence` with the predicted and
realised returns and the query / training-row spreads) and returns the keys. The measurements
on models (spreads, fresh predictions, open-loop errors, off-support shares) are the probes of
:mod:`torchrl_mbrl.diagnostics.probes`, re-exported here.

The keys (:data:`LENS_KEYS` holds the same table):

=================================  ========================================================
key                                meaning
=================================  ========================================================
``fidelity/holdout_nll``           one-step NLL per dimension on the fit's held-out real rows
``fidelity/holdout_mse``           one-step MSE on the fit's held-out real rows
``fidelity/fresh_nll``             one-step NLL per dimension on the transitions collected
                                   since the last fit, scored before refitting
``fidelity/fresh_mse``             one-step MSE on those fresh transitions
``fidelity/open_loop_rmse_h{h}``   RMSE of the model's open-loop prediction ``h`` steps
                                   ahead under the executed actions, from start states along
                                   the executed trajectory (``h`` in :data:`OPEN_LOOP_HORIZONS`)
``uncertainty/coverage_50``        share of fresh targets inside the central 50 % interval
``uncertainty/coverage_90``        the same for 90 % (ideal: the nominal level)
``uncertainty/calibration_error``  mean absolute coverage gap over 19 levels (0 = calibrated)
``uncertainty/sharpness``          mean predicted standard deviation on the fresh rows
``uncertainty/error_rank_corr``    Spearman correlation between the epistemic spread
                                   (ensemble disagreement, GP variance) and the realised
                                   error on fresh rows: does uncertainty rank errors?
``decision/predicted_return``      the model's return for what was executed
``decision/realised_return``       the real return of the same behaviour
``decision/exploitation_gap``      predicted minus realised return
``decision/off_support_fraction``  share of planned / branched states whose epistemic spread
                                   exceeds the training data's 95th percentile
=================================  ========================================================

Units: the one-step numbers (NLL, MSE, sharpness, the spreads compared across states) are
in the model's standardised target units, each dimension divided by the scale the model was
fit with (:attr:`DynamicsModel.target_std`; a GP's target std), so held-out and fresh numbers
compare directly (their difference is the distribution shift) and no dimension dominates.
The open-loop RMSE is in the environment's units (a state trajectory). ``holdout`` keys exist
where the algorithm fits with a holdout split (PETS, MBPO), not for PILCO.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from torchrl_mbrl.diagnostics.probes import (
    OPEN_LOOP_HORIZONS,
    FreshPrediction,
    fresh_prediction,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
    spread_score,
)
from torchrl_mbrl.models.metrics import calibration, gaussian_nll

if TYPE_CHECKING:
    from torchrl_mbrl.diagnostics.probes import LensModel

__all__ = [
    "LENS_KEYS",
    "LENS_PREFIXES",
    "OPEN_LOOP_HORIZONS",
    "DecisionEvidence",
    "FreshPrediction",
    "decision_metrics",
    "fidelity_metrics",
    "lens_keys",
    "lens_row",
    "model_lens_metrics",
    "model_spread",
    "off_support_fraction",
    "open_loop_metrics",
    "rank_correlation",
    "spread_score",
    "uncertainty_metrics",
]

LENS_PREFIXES: tuple[str, ...] = ("fidelity", "uncertainty", "decision")

LENS_KEYS: dict[str, str] = {
    "fidelity/holdout_nll": "one-step NLL per dimension on the fit's held-out real rows",
    "fidelity/holdout_mse": "one-step MSE on the fit's held-out real rows",
    "fidelity/fresh_nll": "one-step NLL per dimension on the transitions collected since the "
    "last fit, scored before refitting",
    "fidelity/fresh_mse": "one-step MSE on the fresh transitions",
    **{
        f"fidelity/open_loop_rmse_h{h}": f"RMSE {h} steps ahead, open-loop under the executed "
        "actions along the executed trajectory"
        for h in OPEN_LOOP_HORIZONS
    },
    "uncertainty/coverage_50": "share of fresh targets inside the central 50 % interval",
    "uncertainty/coverage_90": "share of fresh targets inside the central 90 % interval",
    "uncertainty/calibration_error": "mean absolute coverage gap over 19 levels (0 = calibrated)",
    "uncertainty/sharpness": "mean predicted standard deviation on the fresh rows",
    "uncertainty/error_rank_corr": "Spearman correlation of epistemic spread and realised "
    "error on fresh rows",
    "decision/predicted_return": "the model's return for what was executed",
    "decision/realised_return": "the real return of the same behaviour",
    "decision/exploitation_gap": "predicted minus realised return (positive: optimistic model)",
    "decision/off_support_fraction": "share of planned / branched states whose epistemic spread "
    "exceeds the training data's 95th percentile",
}


def lens_keys(row: Mapping[str, Any], lens: str | None = None) -> list[str]:
    """The lens keys present in ``row`` (all lenses, or the one named ``lens``), in order.

    Examples:
        >>> lens_keys({"return": 1.0, "fidelity/fresh_mse": 0.1, "decision/exploitation_gap": 2})
        ['fidelity/fresh_mse', 'decision/exploitation_gap']
        >>> lens_keys({"fidelity/fresh_mse": 0.1, "decision/exploitation_gap": 2}, "decision")
        ['decision/exploitation_gap']
    """
    if lens is not None and lens not in LENS_PREFIXES:
        raise ValueError(f"lens must be one of {LENS_PREFIXES}, got {lens!r}.")
    prefixes = LENS_PREFIXES if lens is None else (lens,)
    return [k for p in prefixes for k in row if k.startswith(p + "/")]


def rank_correlation(x: Tensor, y: Tensor) -> float:
    """Spearman rank correlation of two `[N]` tensors (``nan`` when undefined).

    Examples:
        >>> rank_correlation(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([10.0, 30.0, 20.0]))
        0.5
    """
    from scipy.stats import spearmanr

    x_np = x.detach().double().cpu().numpy().reshape(-1)
    y_np = y.detach().double().cpu().numpy().reshape(-1)
    if x_np.size < 3 or np.ptp(x_np) == 0 or np.ptp(y_np) == 0:
        return math.nan
    return float(spearmanr(x_np, y_np).statistic)


def _standardise(
    mean: Tensor, var: Tensor, target: Tensor, scale: Tensor | None
) -> tuple[Tensor, Tensor, Tensor]:
    if scale is None:
        return mean, var, target
    s = scale.to(mean).clamp_min(1e-12)
    return mean / s, var / s.pow(2), target / s


def fidelity_metrics(
    mean: Tensor,
    var: Tensor,
    target: Tensor,
    *,
    prefix: str = "fresh",
    scale: Tensor | None = None,
) -> dict[str, float]:
    """``fidelity/{prefix}_nll`` and ``fidelity/{prefix}_mse`` of a Gaussian prediction.

    Args:
        mean (Tensor): `[N, d]` predictive mean; var (Tensor): `[N, d]` total variance;
        target (Tensor): `[N, d]`.
        prefix (str): ``"fresh"`` or ``"holdout"``.
        scale (Tensor, optional): `[d]`; errors and spreads are divided by it (standardised
            units).

    Examples:
        >>> m = fidelity_metrics(torch.zeros(4, 2), torch.ones(4, 2), torch.ones(4, 2))
        >>> m["fidelity/fresh_mse"]
        1.0
    """
    mean, var, target = _standardise(mean, var, target, scale)
    return {
        f"fidelity/{prefix}_nll": float(gaussian_nll(mean, var, target)),
        f"fidelity/{prefix}_mse": float((mean - target).pow(2).mean()),
    }


def uncertainty_metrics(
    mean: Tensor,
    var: Tensor,
    target: Tensor,
    *,
    spread: Tensor | None = None,
    scale: Tensor | None = None,
) -> dict[str, float]:
    """The ``uncertainty/*`` keys of a Gaussian prediction on fresh rows.

    Args:
        mean (Tensor): `[N, d]`; var (Tensor): `[N, d]` total predictive variance;
        target (Tensor): `[N, d]`.
        spread (Tensor, optional): `[N]` epistemic spread per row (default: from ``var``)
            whose rank correlation with the realised error is ``error_rank_corr``.
        scale (Tensor, optional): `[d]`; errors and spreads are divided by it
            (standardised units; ``spread`` is taken as given).
    """
    mean, var, target = _standardise(mean, var, target, scale)
    cal = calibration(mean, var, target)
    err = spread_score((target - mean).pow(2))
    if spread is None:
        spread = spread_score(var)
    return {
        "uncertainty/coverage_50": cal["coverage_50"],
        "uncertainty/coverage_90": cal["coverage_90"],
        "uncertainty/calibration_error": cal["calibration_error"],
        "uncertainty/sharpness": float(var.clamp_min(0.0).sqrt().mean()),
        "uncertainty/error_rank_corr": rank_correlation(spread, err),
    }


def decision_metrics(
    predicted_return: float,
    realised_return: float,
    *,
    off_support: float | None = None,
) -> dict[str, float]:
    """The ``decision/*`` keys.

    Examples:
        >>> decision_metrics(120.0, 80.0, off_support=0.25)["decision/exploitation_gap"]
        40.0
    """
    out = {
        "decision/predicted_return": float(predicted_return),
        "decision/realised_return": float(realised_return),
        "decision/exploitation_gap": float(predicted_return) - float(realised_return),
    }
    if off_support is not None:
        out["decision/off_support_fraction"] = float(off_support)
    return out


@dataclasses.dataclass(frozen=True)
class DecisionEvidence:
    """What the decision lens compares: the model's return for what was executed, the real
    return of the same behaviour, and where the model was queried.

    Attributes:
        predicted_return (float): the model's return (PILCO: ``-predicted_cost``).
        realised_return (float): the real return (PILCO: ``-realised_cost``).
        query_spread (Tensor, optional): `[M]` epistemic spread of the planned / branched
            states the decision rule queried
            (:func:`~torchrl_mbrl.diagnostics.probes.model_spread`).
        reference_spread (Tensor, optional): `[N]` the same at the model's training rows.
            ``decision/off_support_fraction`` is logged only with both (``nan`` where either
            has no rows).
    """

    predicted_return: float
    realised_return: float
    query_spread: Tensor | None = None
    reference_spread: Tensor | None = None


def lens_row(
    fresh: FreshPrediction | None = None,
    *,
    open_loop: Mapping[str, float] | None = None,
    decision: DecisionEvidence | None = None,
) -> dict[str, float]:
    """The lens keys of one retrain (PETS, MBPO) or trial (PILCO): the one orchestration.

    Every algorithm hands over its own pieces, measured on the data collected since the
    model's last fit and before refitting; this function turns them into the row's keys,
    in the same order for all three (fresh fidelity, uncertainty, open-loop, decision):

    - ``fresh``: the model's one-step prediction of the fresh transitions
      (:func:`~torchrl_mbrl.diagnostics.probes.fresh_prediction` for a
      :class:`~torchrl_mbrl.models.DynamicsModel`; a GP's mean and variances for PILCO)
      gives ``fidelity/fresh_*`` and ``uncertainty/*`` in the prediction's standardised
      units, the realised errors ranked against its epistemic spread;
    - ``open_loop``: the ``fidelity/open_loop_rmse_h{h}`` keys of the executed trajectory
      (:func:`~torchrl_mbrl.diagnostics.probes.open_loop_metrics`,
      :func:`~torchrl_mbrl.diagnostics.probes.pooled_open_loop_metrics` or
      :func:`~torchrl_mbrl.diagnostics.probes.path_open_loop_metrics`), copied as given;
    - ``decision``: ``decision/*`` (:func:`decision_metrics`), the off-support share from
      its spreads (:func:`~torchrl_mbrl.diagnostics.probes.off_support_fraction`).

    A piece left ``None`` adds no keys. The pieces are plain values: a caller whose probes
    draw from a random stream measures them in the order above (open-loop draws before the
    decision lens'), so a row does not depend on who assembles it. The ``holdout`` keys come
    from the refit itself and are added by the algorithm after it.

    Args:
        fresh (FreshPrediction, optional): the one-step prediction of the fresh rows.

    Keyword Args:
        open_loop (Mapping[str, float], optional): open-loop RMSE keys.
        decision (DecisionEvidence, optional): predicted vs realised return, query spreads.

    Returns:
        dict[str, float]: the lens keys measured.

    Examples:
        >>> fresh = FreshPrediction(mean=torch.zeros(4, 2), var=torch.ones(4, 2),
        ...                         target=torch.ones(4, 2), epistemic_var=torch.ones(4, 2))
        >>> row = lens_row(fresh, open_loop={"fidelity/open_loop_rmse_h1": 0.5},
        ...                decision=DecisionEvidence(120.0, 80.0))
        >>> row["fidelity/fresh_mse"], row["decision/exploitation_gap"]
        (1.0, 40.0)
        >>> sorted(row) == sorted(lens_keys(row))  # every key is a lens key
        True
        >>> ref = torch.linspace(0.0, 1.0, 101)
        >>> lens_row(decision=DecisionEvidence(1.0, 1.0, torch.tensor([0.5, 2.0]), ref))[
        ...     "decision/off_support_fraction"]
        0.5
    """
    out: dict[str, float] = {}
    if fresh is not None:
        scale = fresh.scale
        out.update(fidelity_metrics(fresh.mean, fresh.var, fresh.target, prefix="fresh",
                                    scale=scale))
        out.update(uncertainty_metrics(fresh.mean, fresh.var, fresh.target,
                                       spread=spread_score(fresh.epistemic_var, scale),
                                       scale=scale))
    if open_loop:
        out.update(open_loop)
    if decision is not None:
        off_support = None
        if decision.query_spread is not None and decision.reference_spread is not None:
            off_support = off_support_fraction(decision.query_spread, decision.reference_spread)
        out.update(decision_metrics(decision.predicted_return, decision.realised_return,
                                    off_support=off_support))
    return out


@torch.no_grad()
def model_lens_metrics(
    model: LensModel, obs: Tensor, action: Tensor, next_obs: Tensor
) -> dict[str, float]:
    """Fidelity and uncertainty of a fitted :class:`DynamicsModel` on fresh transitions.

    Call it with the transitions collected since the model's last fit, before refitting:
    ``lens_row(fresh_prediction(model, obs, action, next_obs))``.

    Args:
        model (DynamicsModel): the current (not yet refitted) model.
        obs (Tensor): `[N, o]`; action (Tensor): `[N, a]`; next_obs (Tensor): `[N, o]`.

    Returns:
        ``fidelity/fresh_nll``, ``fidelity/fresh_mse`` and the ``uncertainty/*`` keys
        (error ranks against the ensemble's disagreement); empty without rows.
    """
    return lens_row(fresh_prediction(model, obs, action, next_obs))
