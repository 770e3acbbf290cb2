"""PILCO's saturating cost and its exact Gaussian expectation; the task costs built from it.

``c(y) = 1 - exp(-(y - z)^T W (y - z) / 2)`` is bounded in ``[0, 1)``: states far from the
target ``z`` all cost about 1, so remote, uncertain predicted states cannot dominate the
expected cost the way they would under a quadratic (the reference text's design point). Its
expectation under ``y ~ N(m, S)`` is analytic::

    E[c] = 1 - det(I + S W)^(-1/2) exp(-(m - z)^T W (I + S W)^-1 (m - z) / 2)

and so is ``E[c^2]`` (the same with ``2 W``), which gives the cost's variance.

For angle states the cost lives in the augmented space ``[x, sin, cos]`` of
:func:`~torchrl_mbrl.pilco.propagation.augment_angles`; :func:`cartpole_tip_cost` and
:func:`pendulum_tip_cost` build the pole-tip-distance costs of the swing-up tasks.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor, nn

__all__ = ["SaturatingCost", "cartpole_tip_cost", "pendulum_tip_cost"]


class SaturatingCost(nn.Module):
    """``c(y) = 1 - exp(-(y - target)^T W (y - target) / 2)`` on selected dims of its input.

    Args:
        target (Tensor): ``[N]`` the target ``z``.
        weights (Tensor): ``[N, N]`` symmetric positive semi-definite ``W`` (for an isotropic
            cost of width ``w``: ``I / w^2``).

    Keyword Args:
        indices (sequence of int, optional): which dims of the input vector ``y`` are the
            ``N`` cost dims (default: all, and the input must have ``N`` dims).
        dtype (torch.dtype): default float64.
        device: default CPU.

    Examples:
        >>> cost = SaturatingCost(torch.zeros(2), torch.eye(2))
        >>> cost(torch.zeros(1, 2, dtype=torch.float64))
        tensor([0.], dtype=torch.float64)
        >>> mean_c, var_c = cost.expected(torch.zeros(2, dtype=torch.float64),
        ...                               torch.eye(2, dtype=torch.float64))
        >>> round(mean_c.item(), 4)  # 1 - det(2 I)^(-1/2)
        0.5
    """

    def __init__(
        self,
        target: Tensor | Sequence[float],
        weights: Tensor | Sequence[Sequence[float]],
        *,
        indices: Sequence[int] | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__()
        target = torch.as_tensor(target, dtype=dtype, device=device).reshape(-1)
        weights = torch.as_tensor(weights, dtype=dtype, device=device)
        n = target.shape[0]
        if weights.shape != (n, n):
            raise ValueError(
                f"weights must be [N, N] = {(n, n)} for a target of size {n}, got "
                f"{tuple(weights.shape)}."
            )
        if not torch.allclose(weights, weights.T):
            raise ValueError("weights must be symmetric; pass (W + W.T) / 2.")
        if float(torch.linalg.eigvalsh(weights).min()) < -1e-10 * float(weights.abs().max()):
            raise ValueError("weights must be positive semi-definite.")
        if indices is not None and len(indices) != n:
            raise ValueError(f"indices must list {n} dims (one per target entry), got {indices}.")
        self.register_buffer("target", target)
        self.register_buffer("weights", weights)
        self.indices = None if indices is None else [int(i) for i in indices]

    def _select(self, y: Tensor) -> Tensor:
        return y if self.indices is None else y[..., self.indices]

    def forward(self, y: Tensor) -> Tensor:
        """The cost ``[...]`` of points ``y`` ``[..., dim]``."""
        diff = self._select(y) - self.target
        return 1.0 - torch.exp(-0.5 * ((diff @ self.weights) * diff).sum(-1))

    def _expected_exp(self, diff: Tensor, cov: Tensor, w: Tensor) -> Tensor:
        # E[exp(-d^T W d / 2)] for d ~ N(diff, cov):
        # det(I + S W)^(-1/2) exp(-diff^T W (I + S W)^-1 diff / 2)
        n = diff.shape[0]
        eye = torch.eye(n, dtype=diff.dtype, device=diff.device)
        b = eye + w @ cov  # (I + W S) = (I + S W)^T: same determinant
        w_tilde = torch.linalg.solve(b, w).T  # W (I + S W)^-1
        w_tilde = 0.5 * (w_tilde + w_tilde.T)
        logdet = torch.linalg.slogdet(b)[1]
        return torch.exp(-0.5 * logdet - 0.5 * diff @ w_tilde @ diff)

    def expected(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor]:
        """Exact ``E[c(y)]`` and ``Var[c(y)]`` for ``y ~ N(mean [dim], cov [dim, dim])``.

        Returns:
            ``(mean_cost, var_cost)``: two scalars, differentiable in ``mean`` and ``cov``.
        """
        if self.indices is not None:
            mean, cov = mean[self.indices], cov[self.indices][:, self.indices]
        if mean.shape != self.target.shape or cov.shape != self.weights.shape:
            raise ValueError(
                f"expected mean [{self.target.shape[0]}] and cov "
                f"{tuple(self.weights.shape)} (after indices), got {tuple(mean.shape)} and "
                f"{tuple(cov.shape)}."
            )
        diff = mean - self.target
        e1 = self._expected_exp(diff, cov, self.weights)
        e2 = self._expected_exp(diff, cov, 2.0 * self.weights)
        return 1.0 - e1, (e2 - e1 * e1).clamp_min(0.0)


def cartpole_tip_cost(
    pole_length: float = 0.5,
    width: float = 0.25,
    *,
    x_index: int = 0,
    sin_index: int = 4,
    cos_index: int = 5,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> SaturatingCost:
    """The cart-pole swing-up cost ``1 - exp(-d^2 / (2 width^2))`` on the augmented state.

    ``d^2 = (x + l sin(theta))^2 + (l cos(theta) + l)^2`` is the squared distance of the pole
    tip ``(x + l sin, -l cos)`` from the upright target ``(0, l)`` (``mbrl/CartPoleSwingUp-v0``,
    ``theta = 0`` hanging down). It is a quadratic form in ``y = [x, sin, cos]`` around
    ``[0, 0, -1]`` with ``W = [[1, l, 0], [l, l^2, 0], [0, 0, l^2]] / width^2``, so the
    expected cost stays analytic. The default indices are those of the augmented state
    ``[x, x_dot, theta, theta_dot, sin, cos]`` of the env's observation.

    Examples:
        >>> cost = cartpole_tip_cost()
        >>> up = torch.tensor([[0.0, 0.0, torch.pi, 0.0, 0.0, -1.0]], dtype=torch.float64)
        >>> cost(up)
        tensor([0.], dtype=torch.float64)
    """
    l = float(pole_length)
    w = torch.tensor([[1.0, l, 0.0], [l, l * l, 0.0], [0.0, 0.0, l * l]], dtype=dtype)
    return SaturatingCost(
        torch.tensor([0.0, 0.0, -1.0], dtype=dtype), w / width**2,
        indices=[x_index, sin_index, cos_index], dtype=dtype, device=device,
    )


def pendulum_tip_cost(
    pole_length: float = 1.0,
    width: float = 0.5,
    *,
    sin_index: int = 2,
    cos_index: int = 3,
    dtype: torch.dtype = torch.float64,
    device: torch.device | str | None = None,
) -> SaturatingCost:
    """Swing-up cost of ``Pendulum-v1`` (``theta = 0`` upright) on the augmented state.

    ``d^2 = l^2 (sin^2 + (cos - 1)^2)`` is the squared distance of the tip from upright;
    the default indices are those of the augmented state ``[theta, theta_dot, sin, cos]``.

    Examples:
        >>> cost = pendulum_tip_cost()
        >>> cost(torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=torch.float64))
        tensor([0.], dtype=torch.float64)
    """
    l2 = float(pole_length) ** 2
    return SaturatingCost(
        torch.tensor([0.0, 1.0], dtype=dtype), torch.eye(2, dtype=dtype) * l2 / width**2,
        indices=[sin_index, cos_index], dtype=dtype, device=device,
    )
