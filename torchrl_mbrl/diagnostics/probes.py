"""Probes: what the lenses measure on a world model, for any algorithm's model.

Each probe computes one quantity the three lenses (:mod:`torchrl_mbrl.diagnostics.lenses`)
report, from a model and real data, and nothing about the algorithm that holds them:

- :func:`spread_score` / :func:`model_spread`: one epistemic spread per row, in the model's
  standardised target units (an ensemble's disagreement, a GP's latent variance);
- :func:`off_support_fraction`: the share of query rows whose spread exceeds the training
  rows' 95th percentile;
- :func:`fresh_prediction`: a :class:`~torchrl_mbrl.models.DynamicsModel`'s one-step
  :class:`FreshPrediction` of fresh transitions (what the fidelity and uncertainty lenses
  score);
- :func:`open_loop_metrics` (one executed trajectory), :func:`pooled_open_loop_metrics` (its
  contiguous pieces, pooled) and :func:`path_open_loop_metrics` (a predicted mean path, e.g.
  PILCO's moment-matched one): the open-loop RMSE ``h`` steps ahead.

:class:`LensModel` says what a model needs for the probes that take one.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Literal, Protocol, runtime_checkable

import numpy as np
import torch
from torch import Tensor

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.models.metrics import open_loop_error

if TYPE_CHECKING:
    from torchrl_mbrl.models.dynamics import DynamicsPrediction

__all__ = [
    "OPEN_LOOP_HORIZONS",
    "FreshPrediction",
    "LensModel",
    "fresh_prediction",
    "model_spread",
    "off_support_fraction",
    "open_loop_metrics",
    "path_open_loop_metrics",
    "pooled_open_loop_metrics",
    "spread_score",
]

#: the horizons ``h`` of the ``fidelity/open_loop_rmse_h{h}`` keys
OPEN_LOOP_HORIZONS: tuple[int, ...] = (1, 5, 10, 25)


@runtime_checkable
class LensModel(Protocol):
    """What the model probes need (:class:`~torchrl_mbrl.models.DynamicsModel` provides it).

    ``predict(obs [N, o], action [N, a])`` returns a prediction with ``next_obs_mean``,
    ``total_var`` and ``epistemic_var`` (each `[N, o]`); ``target_std`` `[o + ...]` is the
    scale the model was fit with (its first ``obs_dim`` entries standardise the state);
    ``input_mean`` lives on the model's device. ``isinstance(model, LensModel)`` tells a
    model with only a fit/sample contract (no lens keys for it) from one the probes can
    score. :func:`open_loop_metrics` also samples (``sample_members``, ``sample``).
    """

    obs_dim: int
    target_std: Tensor
    input_mean: Tensor

    def predict(
        self, obs: Tensor, action: Tensor, *, allow_nonfinite: bool = False
    ) -> DynamicsPrediction: ...


def spread_score(var: Tensor, scale: Tensor | None = None) -> Tensor:
    """One spread per row: ``sqrt(mean_d var_d / scale_d**2)``.

    Args:
        var (Tensor): `[N, d]` (or `[N]`) variances.
        scale (Tensor, optional): `[d]` per-dimension scale (e.g. the model's target std), so
            dimensions of different units weigh alike.

    Returns:
        Tensor `[N]`.

    Examples:
        >>> spread_score(torch.tensor([[4.0, 4.0], [1.0, 0.0]]), torch.tensor([2.0, 1.0]))
        tensor([1.5811, 0.3536])
    """
    if var.dim() == 1:
        var = var.unsqueeze(-1)
    if scale is not None:
        var = var / scale.to(var).pow(2).clamp_min(1e-12)
    return var.mean(-1).clamp_min(0.0).sqrt()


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
        >>> off_support_fraction(torch.zeros(0), ref)
        nan
    """
    if query_spread.numel() == 0 or reference_spread.numel() == 0:
        return math.nan
    ref = reference_spread.detach().double().reshape(-1)
    level = torch.quantile(ref, quantile)
    return float((query_spread.detach().double().reshape(-1) > level).double().mean())


@torch.no_grad()
def model_spread(
    model: LensModel,
    obs: Tensor,
    action: Tensor,
    *,
    nonfinite: Literal["raise", "inf"] = "raise",
) -> Tensor:
    """The epistemic spread `[N]` of ``model`` at rows ``obs`` `[N, o]`, ``action`` `[N, a]`.

    The ensemble's disagreement (``epistemic_var``) in the model's standardised target
    units (:func:`spread_score` with the first ``obs_dim`` entries of ``target_std``).
    Compare planned or branched states' spread with the training rows' in
    :func:`off_support_fraction`.

    Args:
        model (LensModel): a fitted :class:`~torchrl_mbrl.models.DynamicsModel`.
        obs (Tensor): `[N, o]`; action (Tensor): `[N, a]` (any device and float dtype).

    Keyword Args:
        nonfinite (str): ``"raise"`` (default): a NaN/inf prediction raises the model's
            :class:`~torchrl_mbrl._common.nonfinite.NonFiniteError`; the spread lives on the
            model's device. ``"inf"``: a row whose state, action or prediction is not finite
            gets spread ``inf`` (a diverged imagined state is off the support by any
            measure); the finite rows are predicted alone and the spread is on the CPU.

    Returns:
        Tensor `[N]`.
    """
    dev = model.input_mean.device
    scale = model.target_std[..., : model.obs_dim]
    if nonfinite == "raise":
        pred = model.predict(obs.to(dev, torch.float32), action.to(dev, torch.float32))
        return spread_score(pred.epistemic_var, scale)
    if nonfinite != "inf":
        raise ValueError(f"nonfinite must be 'raise' or 'inf', got {nonfinite!r}.")
    spread = torch.full((obs.shape[0],), math.inf)
    finite = torch.isfinite(obs).all(-1) & torch.isfinite(action).all(-1)
    if bool(finite.any()):
        pred = model.predict(obs[finite].to(dev, torch.float32),
                             action[finite].to(dev, torch.float32), allow_nonfinite=True)
        s = spread_score(pred.epistemic_var, scale).cpu()
        spread[finite] = torch.where(torch.isfinite(s), s, math.inf)
    return spread


@dataclasses.dataclass(frozen=True)
class FreshPrediction:
    """A model's one-step predictive Gaussian on fresh real transitions, with its targets.

    What the fidelity and uncertainty lenses score
    (:func:`~torchrl_mbrl.diagnostics.lenses.lens_row`). The model, not the algorithm,
    decides what the target is (a next state, a GP's state increment).

    Attributes:
        mean (Tensor): `[N, d]` predictive mean.
        var (Tensor): `[N, d]` total predictive variance (aleatoric + epistemic).
        target (Tensor): `[N, d]` the realised targets.
        epistemic_var (Tensor): `[N, d]` the model-uncertainty part of ``var`` (ensemble
            disagreement, a GP's latent variance): what the realised errors are ranked
            against.
        scale (Tensor, optional): `[d]` the scale the model was fit with; errors and spreads
            are divided by it (standardised units), ``None`` keeps raw units.
    """

    mean: Tensor
    var: Tensor
    target: Tensor
    epistemic_var: Tensor
    scale: Tensor | None = None


@torch.no_grad()
def fresh_prediction(
    model: LensModel, obs: Tensor, action: Tensor, next_obs: Tensor
) -> FreshPrediction | None:
    """A :class:`~torchrl_mbrl.models.DynamicsModel`'s :class:`FreshPrediction` of transitions.

    Call it with the transitions collected since the model's last fit, before refitting.

    Args:
        model (LensModel): the current (not yet refitted) model.
        obs (Tensor): `[N, o]`; action (Tensor): `[N, a]`; next_obs (Tensor): `[N, o]`.

    Returns:
        The next-state prediction (float32, on the model's device) scaled by the model's
        target std, or ``None`` without rows.
    """
    if obs.shape[0] == 0:
        return None
    dev = model.input_mean.device
    obs, action, next_obs = (t.to(dev, torch.float32) for t in (obs, action, next_obs))
    pred = model.predict(obs, action)
    return FreshPrediction(
        mean=pred.next_obs_mean, var=pred.total_var, target=next_obs,
        epistemic_var=pred.epistemic_var, scale=model.target_std[..., : model.obs_dim],
    )


@torch.no_grad()
def open_loop_metrics(
    model: LensModel,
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


@torch.no_grad()
def pooled_open_loop_metrics(
    model: LensModel,
    pieces: Iterable[tuple[Tensor, Tensor]],
    *,
    horizons: Sequence[int] = OPEN_LOOP_HORIZONS,
    max_starts: int = 32,
    generator: torch.Generator | None = None,
) -> dict[str, float]:
    """:func:`open_loop_metrics` of each contiguous piece of trajectory, pooled per horizon.

    Where the executed data breaks (episode ends, several envs, a dropped transition), each
    unbroken piece is rolled on its own and the pieces' RMSEs are pooled per horizon,
    weighted by their windows: ``sqrt(sum_i n_i rmse_i**2 / sum_i n_i)``. A piece whose
    rollout diverges (:class:`~torchrl_mbrl._common.nonfinite.NonFiniteError`) or is shorter
    than every horizon adds nothing.

    Args:
        model (DynamicsModel): the model that acted on the trajectory.
        pieces (iterable of (Tensor, Tensor)): per piece, ``obs`` `[T + 1, o]` and
            ``actions`` `[T, a]`, rolled in this order (the generator's draws follow it).
        horizons (Sequence[int]): which horizons to report.
        max_starts (int): windows per piece (:func:`open_loop_metrics`).
        generator (torch.Generator, optional): the rollouts' randomness.

    Returns:
        ``fidelity/open_loop_rmse_h{h}`` for every horizon some piece reached.
    """
    sq_sum: dict[str, float] = {}
    windows: dict[str, int] = {}
    for obs, actions in pieces:
        try:
            piece = open_loop_metrics(model, obs, actions, horizons=horizons,
                                      max_starts=max_starts, generator=generator)
        except NonFiniteError:
            continue  # a model that diverges here has no finite open-loop error to pool
        if not piece:
            continue
        h_max = max(int(k.rsplit("_h", 1)[1]) for k in piece)
        count = min(max_starts, actions.shape[0] - h_max + 1)  # open_loop_metrics' windows
        for key, value in piece.items():
            sq_sum[key] = sq_sum.get(key, 0.0) + count * value**2
            windows[key] = windows.get(key, 0) + count
    out: dict[str, float] = {}
    for h in horizons:
        key = f"fidelity/open_loop_rmse_h{h}"
        if windows.get(key):
            out[key] = math.sqrt(sq_sum[key] / windows[key])
    return out


def path_open_loop_metrics(
    predicted: Sequence[Tensor],
    executed: np.ndarray,
    *,
    angle_dims: Sequence[int] = (),
    horizons: Sequence[int] = OPEN_LOOP_HORIZONS,
) -> dict[str, float]:
    """``fidelity/open_loop_rmse_h{h}`` of one predicted mean path against the executed one.

    For a model that predicts the state distribution's path from the start (PILCO's moment
    matching under the policy) rather than rolling particles: the error at step ``h`` is
    the predicted mean ``h`` steps ahead minus the executed state at step ``h``, angles
    wrapped to ``[-pi, pi]``, RMSE over the state's dimensions (env units).

    Args:
        predicted (sequence of Tensor): the predicted means ``x_0 .. x_H``, `[D]` each.
        executed (np.ndarray): `[T + 1, D]` the executed states ``x_0 .. x_T``.
        angle_dims (sequence of int): state dimensions that are angles.
        horizons (Sequence[int]): which horizons to report (those both paths reach).

    Examples:
        >>> path = [torch.tensor([0.0, 0.0]), torch.tensor([3.0, 1.0])]
        >>> path_open_loop_metrics(path, np.array([[0.0, 0.0], [3.0 - 2 * np.pi, 0.0]]),
        ...                        angle_dims=[0])
        {'fidelity/open_loop_rmse_h1': 0.7071067811865476}
    """
    out: dict[str, float] = {}
    for h in horizons:
        if h < len(predicted) and h < executed.shape[0]:
            err = predicted[h].cpu().numpy() - executed[h]
            if angle_dims:
                ad = list(angle_dims)
                err[ad] = np.arctan2(np.sin(err[ad]), np.cos(err[ad]))
            out[f"fidelity/open_loop_rmse_h{h}"] = float(np.sqrt(np.mean(err**2)))
    return out
