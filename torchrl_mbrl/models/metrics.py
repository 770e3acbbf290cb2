"""Model-quality metrics for PETS/MBPO logging: holdout NLL/MSE, calibration, open-loop error.

Calibration is checked on the Gaussian with the ensemble's total (mixture) variance: the
share of held-out targets inside the central ``p`` interval should be close to ``p``. A
model can have a good NLL and still be over- or under-confident in one direction; coverage
shows which. The open-loop error measures what planners actually rely on: predictions many
steps ahead under a fixed action sequence, where one-step errors compound.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torch import Tensor

if TYPE_CHECKING:
    from torchrl_mbrl.models.dynamics import DynamicsModel

__all__ = [
    "OpenLoopError",
    "calibration",
    "evaluate_dynamics",
    "gaussian_nll",
    "mixture_nll",
    "open_loop_error",
]

_LOG_2PI = math.log(2.0 * math.pi)


def gaussian_nll(mean: Tensor, var: Tensor, target: Tensor) -> Tensor:
    """Mean NLL per element of ``target`` under ``N(mean, var)`` (all `[..., d]`), scalar."""
    var = var.clamp_min(1e-12)
    return (0.5 * ((target - mean).pow(2) / var + var.log() + _LOG_2PI)).mean()


def mixture_nll(member_mean: Tensor, member_var: Tensor, target: Tensor) -> Tensor:
    """Mean NLL per element under the equal-weight mixture of diagonal member Gaussians.

    Args:
        member_mean (Tensor): `[E, B, d]`.
        member_var (Tensor): `[E, B, d]`.
        target (Tensor): `[B, d]`.

    Returns:
        Scalar; the mixture density of each row factorises per member, not per dimension, so
        this is ``-mean_b log mean_e prod_d N(y_bd; mu_ebd, var_ebd)`` divided by ``d``.
    """
    var = member_var.clamp_min(1e-12)
    log_p = -0.5 * ((target - member_mean).pow(2) / var + var.log() + _LOG_2PI)
    log_mix = torch.logsumexp(log_p.sum(-1), dim=0) - math.log(member_mean.shape[0])
    return -log_mix.mean() / target.shape[-1]


def calibration(
    mean: Tensor,
    var: Tensor,
    target: Tensor,
    levels: Sequence[float] = (0.5, 0.9),
    num_grid: int = 19,
) -> dict[str, float]:
    """Coverage of central Gaussian intervals and a calibration error.

    Args:
        mean (Tensor): `[B, d]` predictive mean.
        var (Tensor): `[B, d]` predictive variance (total, for an ensemble).
        target (Tensor): `[B, d]`.
        levels (Sequence[float]): nominal levels to report as ``coverage_<pct>``.
        num_grid (int): levels ``p = 1/(n+1), ..., n/(n+1)`` for the calibration error.

    Returns:
        ``{"coverage_50": ..., "coverage_90": ..., "calibration_error": ...}`` where the
        error is the mean absolute gap between observed and nominal coverage over the grid
        (0 for a calibrated model, up to ~0.5 for a useless one).

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> y = torch.randn(20000, 1, generator=g)
        >>> c = calibration(torch.zeros(20000, 1), torch.ones(20000, 1), y)
        >>> round(c["coverage_90"], 2), c["calibration_error"] < 0.01
        (0.9, True)
    """
    z = ((target - mean).abs() / var.clamp_min(1e-12).sqrt()).reshape(-1)

    def coverage(p: float) -> float:
        half_width = float(torch.special.ndtri(torch.tensor((1.0 + p) / 2.0, dtype=torch.float64)))
        return float((z <= half_width).float().mean())

    out = {f"coverage_{round(100 * p)}": coverage(p) for p in levels}
    grid = [(i + 1) / (num_grid + 1) for i in range(num_grid)]
    out["calibration_error"] = sum(abs(coverage(p) - p) for p in grid) / num_grid
    return out


@torch.no_grad()
def evaluate_dynamics(
    model: DynamicsModel,
    obs: Tensor,
    action: Tensor,
    next_obs: Tensor,
    reward: Tensor | None = None,
) -> dict[str, float]:
    """Held-out quality of a :class:`DynamicsModel` on transitions, in the env's units.

    Args:
        model (DynamicsModel): a fitted model.
        obs (Tensor): `[N, o]`; action (Tensor): `[N, a]`; next_obs (Tensor): `[N, o]`.
        reward (Tensor, optional): `[N]`, scored when the model learns rewards.

    Returns:
        ``nll`` (Gaussian with total variance), ``mixture_nll``, ``mse``, ``zero_delta_mse``
        (predicting ``next_obs = obs``), ``aleatoric_var`` and ``epistemic_var`` (means over
        rows and dims, kept separate), the calibration entries of :func:`calibration`, and
        ``reward_mse`` when applicable. NLLs are per dimension.
    """
    dev = model.input_mean.device
    obs, action, next_obs = (t.to(dev, torch.float32) for t in (obs, action, next_obs))
    pred = model.predict(obs, action)
    out: dict[str, float] = {
        "nll": float(gaussian_nll(pred.next_obs_mean, pred.total_var, next_obs)),
        "mse": float((pred.next_obs_mean - next_obs).pow(2).mean()),
        "zero_delta_mse": float((obs - next_obs).pow(2).mean()),
        "aleatoric_var": float(pred.aleatoric_var.mean()),
        "epistemic_var": float(pred.epistemic_var.mean()),
    }
    # The exact mixture NLL needs per-member variances in env units.
    x = model._norm_inputs(obs, action)
    mean_m, log_var_m = model.ensemble(x, model.elite_indices)
    std = model.target_std
    o = model.obs_dim
    member_mean = obs + (mean_m * std + model.target_mean)[..., :o]
    member_var = (log_var_m.exp() * std.pow(2))[..., :o]
    if not model.ensemble.deterministic:
        out["mixture_nll"] = float(mixture_nll(member_mean, member_var, next_obs))
    out.update(calibration(pred.next_obs_mean, pred.total_var, next_obs))
    if model.learn_reward and reward is not None and pred.reward_mean is not None:
        out["reward_mse"] = float((pred.reward_mean - reward.to(dev).reshape(-1)).pow(2).mean())
    return out


@dataclasses.dataclass
class OpenLoopError:
    """Open-loop prediction error versus horizon.

    Attributes:
        horizon (Tensor): `[T]` steps ahead, ``1 .. T``.
        rmse (Tensor): `[T]` RMSE of the particle-mean prediction over trajectories and dims.
        particle_std (Tensor): `[T]` mean spread of the particles (the model's own uncertainty
            at that horizon), to compare with ``rmse``.
        zero_delta_rmse (Tensor): `[T]` RMSE of predicting the start state at every step.
    """

    horizon: Tensor
    rmse: Tensor
    particle_std: Tensor
    zero_delta_rmse: Tensor

    def as_dict(self) -> dict[str, list[float]]:
        return {
            k: getattr(self, k).tolist()
            for k in ("horizon", "rmse", "particle_std", "zero_delta_rmse")
        }


@torch.no_grad()
def open_loop_error(
    model: DynamicsModel,
    obs: Tensor,
    actions: Tensor,
    *,
    num_particles: int = 20,
    propagation: str = "tsinf",
    generator: torch.Generator | None = None,
) -> OpenLoopError:
    """Roll the model open-loop along held-out trajectories and measure error per horizon.

    Args:
        model (DynamicsModel): a fitted model.
        obs (Tensor): `[K, T + 1, o]` observed trajectories (or `[T + 1, o]`).
        actions (Tensor): `[K, T, a]` the actions taken (or `[T, a]`).
        num_particles (int): particles per trajectory.
        propagation (str): ``"tsinf"``, ``"ts1"`` or ``"expectation"``.
        generator (torch.Generator, optional): member and noise draws.

    Returns:
        OpenLoopError with `[T]` entries.
    """
    if obs.dim() == 2:
        obs, actions = obs.unsqueeze(0), actions.unsqueeze(0)
    if obs.dim() != 3 or actions.dim() != 3 or obs.shape[1] != actions.shape[1] + 1:
        raise ValueError(
            "open_loop_error expects obs [K, T+1, o] and actions [K, T, a], got "
            f"{tuple(obs.shape)} and {tuple(actions.shape)}."
        )
    dev = model.input_mean.device
    obs, actions = obs.to(dev, torch.float32), actions.to(dev, torch.float32)
    k, t_plus_1, o = obs.shape
    horizon = t_plus_1 - 1
    state = obs[:, :1].expand(k, num_particles, o).clone()
    member = model.sample_members((k, num_particles), generator)
    rmse, spread, zero = [], [], []
    for t in range(horizon):
        act = actions[:, t : t + 1].expand(k, num_particles, -1)
        state, _, member = model.sample(
            state, act, member, propagation=propagation, generator=generator
        )
        truth = obs[:, t + 1]
        rmse.append((state.mean(1) - truth).pow(2).mean().sqrt())
        spread.append(state.std(1).mean() if num_particles > 1 else state.new_zeros(()))
        zero.append((obs[:, 0] - truth).pow(2).mean().sqrt())
    return OpenLoopError(
        horizon=torch.arange(1, horizon + 1),
        rmse=torch.stack(rmse).cpu(),
        particle_std=torch.stack(spread).cpu(),
        zero_delta_rmse=torch.stack(zero).cpu(),
    )
