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

import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import Tensor

from torchrl_mbrl.models.metrics import calibration, gaussian_nll, open_loop_error

if TYPE_CHECKING:
    from torchrl_mbrl.models.dynamics import DynamicsModel

__all__ = [
    "LENS_KEYS",
    "LENS_PREFIXES",
    "OPEN_LOOP_HORIZONS",
    "decision_metrics",
    "fidelity_metrics",
    "lens_keys",
    "model_lens_metrics",
    "model_spread",
    "off_support_fraction",
    "open_loop_metrics",
    "rank_correlation",
    "spread_score",
    "uncertainty_metrics",
]

LENS_PREFIXES: tuple[str, ...] = ("fidelity", "uncertainty", "decision")
OPEN_LOOP_HORIZONS: tuple[int, ...] = (1, 5, 10, 25)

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


def spread_score(var: Tensor, scale: Tensor | None = None) -> Tensor:
    """One spread per row: ``sqrt(mean_d var_d / scale_d**2)``.

    Args:
        var (Tensor): `[N, d]` (or `[N]`) variances.
        scale (Tensor, optional): `[d]` per-dimension scale (e.g. the model's target std), so
            dimensions of different units weigh alike.

    Returns:
        Tensor `[N]`.
    """
    if var.dim() == 1:
        var = var.unsqueeze(-1)
    if scale is not None:
        var = var / scale.to(var).pow(2).clamp_min(1e-12)
    return var.mean(-1).clamp_min(0.0).sqrt()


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


def off_support_fraction(
    query_spread: Tensor, reference_spread: Tensor, quantile: float = 0.95
) -> float:
    """Share of query rows whose spread exceeds the reference's ``quantile``.

    Args:
        query_spread (Tensor): `[M]` epistemic spread of planned / branched states.
        reference_spread (Tensor): `[N]` the same on the model's training inputs.
        quantile (float): the reference level; on-support queries give about ``1 - quantile``.

    Returns:
        A share in ``[0, 1]`` (``nan`` without rows).

    Examples:
        >>> ref = torch.linspace(0.0, 1.0, 101)
        >>> off_support_fraction(torch.tensor([0.5, 0.99, 2.0, 3.0]), ref)
        0.75
    """
    if query_spread.numel() == 0 or reference_spread.numel() == 0:
        return math.nan
    ref = reference_spread.detach().double().reshape(-1)
    level = torch.quantile(ref, quantile)
    return float((query_spread.detach().double().reshape(-1) > level).double().mean())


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


def _spread(model: DynamicsModel, var: Tensor) -> Tensor:
    return spread_score(var, model.target_std[..., : model.obs_dim])


@torch.no_grad()
def model_lens_metrics(
    model: DynamicsModel, obs: Tensor, action: Tensor, next_obs: Tensor
) -> dict[str, float]:
    """Fidelity and uncertainty of a fitted :class:`DynamicsModel` on fresh transitions.

    Call it with the transitions collected since the model's last fit, before refitting.

    Args:
        model (DynamicsModel): the current (not yet refitted) model.
        obs (Tensor): `[N, o]`; action (Tensor): `[N, a]`; next_obs (Tensor): `[N, o]`.

    Returns:
        ``fidelity/fresh_nll``, ``fidelity/fresh_mse`` and the ``uncertainty/*`` keys
        (error ranks against the ensemble's disagreement); empty without rows.
    """
    if obs.shape[0] == 0:
        return {}
    dev = model.input_mean.device
    obs, action, next_obs = (t.to(dev, torch.float32) for t in (obs, action, next_obs))
    pred = model.predict(obs, action)
    scale = model.target_std[..., : model.obs_dim]
    out = fidelity_metrics(
        pred.next_obs_mean, pred.total_var, next_obs, prefix="fresh", scale=scale
    )
    out.update(
        uncertainty_metrics(
            pred.next_obs_mean, pred.total_var, next_obs,
            spread=_spread(model, pred.epistemic_var), scale=scale,
        )
    )
    return out


@torch.no_grad()
def model_spread(model: DynamicsModel, obs: Tensor, action: Tensor) -> Tensor:
    """The epistemic spread `[N]` of ``model`` at rows ``obs`` `[N, o]`, ``action`` `[N, a]`
    (compare planned states' spread with the training rows' in :func:`off_support_fraction`)."""
    dev = model.input_mean.device
    pred = model.predict(obs.to(dev, torch.float32), action.to(dev, torch.float32))
    return _spread(model, pred.epistemic_var)


@torch.no_grad()
def open_loop_metrics(
    model: DynamicsModel,
    obs: Tensor,
    actions: Tensor,
    *,
    horizons: Sequence[int] = OPEN_LOOP_HORIZONS,
    max_starts: int = 32,
    num_particles: int = 20,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """``fidelity/open_loop_rmse_h{h}`` along one executed trajectory.

    Windows of the longest usable horizon start at up to ``max_starts`` evenly spaced steps;
    the model rolls each open-loop under the executed actions (TS-inf particles).

    Args:
        model (DynamicsModel): the model that planned the trajectory.
        obs (Tensor): `[T + 1, o]` the executed trajectory's observations.
        actions (Tensor): `[T, a]` its actions.
        horizons (Sequence[int]): which horizons to report (those ``<= T``).
        max_starts (int): how many windows.
        num_particles (int): particles per window.
        generator (torch.Generator, optional): the rollouts' randomness.
    """
    steps = actions.shape[0]
    usable = [h for h in horizons if h <= steps]
    if not usable:
        return {}
    h_max = max(usable)
    last_start = steps - h_max
    starts = torch.linspace(0, last_start, min(max_starts, last_start + 1)).round().long()
    starts = torch.unique(starts)
    win_obs = torch.stack([obs[s : s + h_max + 1] for s in starts.tolist()])
    win_act = torch.stack([actions[s : s + h_max] for s in starts.tolist()])
    err = open_loop_error(
        model, win_obs, win_act, num_particles=num_particles, generator=generator
    )
    return {f"fidelity/open_loop_rmse_h{h}": float(err.rmse[h - 1]) for h in usable}
