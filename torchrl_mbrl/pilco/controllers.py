"""PILCO controllers with analytic moments: linear and RBF-network policies with sin squashing.

A controller maps the (trig-augmented) state ``p`` ``[P]`` to an action ``[A]`` in the env's
own units. For a Gaussian input it returns exact action moments and the input-output
covariance ``Cov[p, u]`` (:meth:`moment_match`), which :func:`~torchrl_mbrl.pilco.propagate`
chains through the dynamics model. The bounded action comes from a squashing of the
unbounded pre-action ``u~`` (``center + e * sin(u~)`` or PILCO's smoother
``center + e * (9 sin(u~) + sin(3 u~)) / 8``), whose Gaussian moments are exact
(:func:`~torchrl_mbrl.pilco.propagation.trig_moments`).
"""

from __future__ import annotations

import contextlib
import math  # noqa: F401 - used by the doctests
from collections.abc import Iterator
from contextlib import AbstractContextManager
from typing import Protocol, runtime_checkable

import torch
from torch import Tensor, nn

from torchrl_mbrl.pilco.moments import se_kernel, se_moment_match
from torchrl_mbrl.pilco.propagation import trig_moments

__all__ = ["CachesWeights", "LinearController", "RBFController", "Squash"]

_SQUASHES = ("sin", "sin3", "none")


@runtime_checkable
class CachesWeights(Protocol):
    """A controller that computes weights derived from its parameters once per rollout.

    Optional for a PILCO controller: the trainer runs each moment-matched rollout inside
    ``cached_weights()`` when the controller has it (:class:`RBFController` does), and
    without it otherwise.
    """

    def cached_weights(self) -> AbstractContextManager[None]: ...


def _as_bounds(
    action_dim: int,
    max_action: float | Tensor | None,
    action_low: float | Tensor | None,
    action_high: float | Tensor | None,
    dtype: torch.dtype,
    device: torch.device | str | None,
) -> tuple[Tensor, Tensor]:
    if max_action is not None:
        if action_low is not None or action_high is not None:
            raise ValueError("pass either max_action or action_low/action_high, not both.")
        high = torch.as_tensor(max_action, dtype=dtype, device=device).expand(action_dim)
        low = -high
    elif action_low is not None and action_high is not None:
        low = torch.as_tensor(action_low, dtype=dtype, device=device).expand(action_dim)
        high = torch.as_tensor(action_high, dtype=dtype, device=device).expand(action_dim)
    else:
        raise ValueError(
            "a PILCO controller needs action bounds: pass max_action=... (symmetric) or "
            "action_low=... and action_high=... (e.g. from env.action_space.low/high)."
        )
    if not bool(torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
        raise ValueError(f"action bounds must be finite with high > low; got {low} and {high}.")
    return low.clone(), high.clone()


class Squash(nn.Module):
    """Squashing of a pre-action ``u~`` ``[..., A]`` into the box ``[low, high]``.

    - ``"sin"``: ``center + e * sin(u~)``;
    - ``"sin3"``: ``center + e * (9 sin(u~) + sin(3 u~)) / 8`` (PILCO's ``gSat``: flatter at the
      bounds, so saturated actions stay saturated under small changes);
    - ``"none"``: ``u~`` itself (no bounds enforced; the env clips).

    with ``center = (high + low) / 2`` and ``e = (high - low) / 2``.

    Args:
        low (Tensor): ``[A]``.
        high (Tensor): ``[A]``.
        kind (str): ``"sin"``, ``"sin3"`` or ``"none"``.

    Examples:
        >>> sq = Squash(-torch.ones(1, dtype=torch.float64), torch.ones(1, dtype=torch.float64))
        >>> sq(torch.tensor([[math.pi / 2]], dtype=torch.float64))
        tensor([[1.]], dtype=torch.float64)
    """

    def __init__(self, low: Tensor, high: Tensor, kind: str = "sin3") -> None:
        super().__init__()
        if kind not in _SQUASHES:
            raise ValueError(f"squash must be one of {_SQUASHES}, got {kind!r}.")
        self.kind = kind
        self.register_buffer("center", 0.5 * (high + low))
        self.register_buffer("scale", 0.5 * (high - low))
        a = low.shape[0]
        eye = torch.eye(a, dtype=low.dtype, device=low.device)
        if kind == "sin":
            freqs, mix = eye, torch.diag(self.scale)
        elif kind == "sin3":
            freqs = torch.cat([eye, 3.0 * eye])
            mix = torch.cat([torch.diag(9.0 * self.scale / 8.0), torch.diag(self.scale / 8.0)], 1)
        else:
            freqs, mix = eye, eye
        self.register_buffer("freqs", freqs)  # [L, A]
        self.register_buffer("mix", mix)  # [A, L]: u = center + mix @ features

    def forward(self, pre_action: Tensor) -> Tensor:
        if self.kind == "none":
            return pre_action
        feats = torch.sin(pre_action @ self.freqs.T)  # [..., L]
        return self.center + feats @ self.mix.T

    def moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Exact moments of the squashed action for ``u~ ~ N(mean [A], cov [A, A])``.

        Returns:
            ``(mean_u [A], cov_u [A, A], J [A, A])`` where ``Cov[y, u] = Cov[y, u~] @ J`` for any
            ``y`` jointly Gaussian with ``u~`` (``J = E[du / du~]^T``, Stein's lemma).
        """
        if self.kind == "none":
            return mean, cov, torch.eye(mean.shape[0], dtype=mean.dtype, device=mean.device)
        mf, sf, grad = trig_moments(mean, cov, self.freqs)
        mean_u = self.center + self.mix @ mf
        cov_u = self.mix @ sf @ self.mix.T
        return mean_u, 0.5 * (cov_u + cov_u.T), grad @ self.mix.T


class _Controller(nn.Module):
    """Shared parts: bounds, squashing, ``forward`` and ``moment_match`` around ``_pre``."""

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        *,
        max_action: float | Tensor | None,
        action_low: float | Tensor | None,
        action_high: float | Tensor | None,
        squash: str,
        dtype: torch.dtype,
        device: torch.device | str | None,
    ) -> None:
        super().__init__()
        if in_features < 1 or action_dim < 1:
            raise ValueError(
                f"in_features and action_dim must be >= 1, got {in_features}, {action_dim}."
            )
        self.in_features, self.action_dim = int(in_features), int(action_dim)
        low, high = _as_bounds(action_dim, max_action, action_low, action_high, dtype, device)
        self.squash = Squash(low, high, squash)

    def _check(self, x: Tensor) -> None:
        if x.shape[-1] != self.in_features:
            raise ValueError(
                f"{type(self).__name__} expects inputs [..., {self.in_features}] (the augmented "
                f"state [non-angle dims, sin, cos]); got {tuple(x.shape)}."
            )

    def pre_action(self, x: Tensor) -> Tensor:  # pragma: no cover - overridden
        raise NotImplementedError

    def pre_moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        raise NotImplementedError  # pragma: no cover - overridden

    def forward(self, x: Tensor) -> Tensor:
        """Deterministic action ``[..., A]`` of inputs ``x`` ``[..., P]``."""
        self._check(x)
        return self.squash(self.pre_action(x))

    def moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Action moments for ``x ~ N(mean [P], cov [P, P])``.

        Returns:
            ``(mean_u [A], cov_u [A, A], cross_cov [P, A])`` with ``cross_cov = Cov[x, u]``;
            exact for the linear controller, exact up to the Gaussian projection of the
            pre-action for the RBF controller (its squashing sees ``u~`` as Gaussian, as in PILCO).
        """
        self._check(mean)
        m_pre, s_pre, c_pre = self.pre_moment_match(mean, cov)
        mean_u, cov_u, jac = self.squash.moment_match(m_pre, s_pre)
        return mean_u, cov_u, c_pre @ jac


class LinearController(_Controller):
    """``u = squash(W x + b)``: PILCO's linear policy.

    Args:
        in_features (int): ``P``, the size of the augmented state ``[non-angle dims, sin, cos]``.
        action_dim (int): ``A``.

    Keyword Args:
        max_action (float or Tensor, optional): symmetric bounds ``[-max_action, max_action]``.
        action_low, action_high (float or Tensor, optional): general bounds instead.
        squash (str): ``"sin3"`` (default), ``"sin"`` or ``"none"``.
        init_std (float): std of the initial weights (default 0.1); the bias starts at 0.
        seed (int, optional): seed of the initial weights.
        dtype (torch.dtype): default float64 (PILCO's analytic moments need it).
        device: where the parameters live (default CPU).

    Examples:
        >>> ctrl = LinearController(5, 1, max_action=10.0, seed=0)
        >>> m, S = torch.zeros(5, dtype=torch.float64), 0.01 * torch.eye(5, dtype=torch.float64)
        >>> mu, Su, C = ctrl.moment_match(m, S)
        >>> mu.shape, Su.shape, C.shape
        (torch.Size([1]), torch.Size([1, 1]), torch.Size([5, 1]))
    """

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        *,
        max_action: float | Tensor | None = None,
        action_low: float | Tensor | None = None,
        action_high: float | Tensor | None = None,
        squash: str = "sin3",
        init_std: float = 0.1,
        seed: int | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(
            in_features, action_dim, max_action=max_action, action_low=action_low,
            action_high=action_high, squash=squash, dtype=dtype, device=device,
        )
        gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
        w = init_std * torch.randn(action_dim, in_features, generator=gen, dtype=dtype)
        self.weight = nn.Parameter(w.to(device))
        self.bias = nn.Parameter(torch.zeros(action_dim, dtype=dtype, device=device))

    def pre_action(self, x: Tensor) -> Tensor:
        return x @ self.weight.T + self.bias

    def pre_moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        w = self.weight
        return w @ mean + self.bias, w @ cov @ w.T, cov @ w.T


class RBFController(_Controller):
    """``u = squash(sum_i beta_i k(x, c_i))``: PILCO's RBF-network policy (a deterministic GP mean).

    The network is the posterior mean of a GP with pseudo-inputs ``c`` ``[N, P]`` and
    pseudo-targets ``t`` ``[N, A]`` (the parameters, with the ARD length scales ``[A, P]``),
    unit signal variance and a fixed small noise variance ``noise_var``:
    ``beta_a = (K_a + noise_var I)^-1 t_a``. Its moments under a Gaussian input are the
    GP helper's exact SE moment matching (:func:`~torchrl_mbrl.pilco.moments.se_moment_match`)
    without model variance.

    Args:
        in_features (int): ``P``, the size of the augmented state ``[non-angle dims, sin, cos]``.
        action_dim (int): ``A``.
        num_basis (int): ``N``, the number of pseudo-inputs (default 50).

    Keyword Args:
        max_action (float or Tensor, optional): as for :class:`LinearController`.
        action_low (Tensor, optional): as for :class:`LinearController`.
        action_high (Tensor, optional): as for :class:`LinearController`.
        squash (str): as for :class:`LinearController`.
        seed (int, optional): as for :class:`LinearController`.
        dtype (torch.dtype): as for :class:`LinearController`.
        device (torch.device or str, optional): as for :class:`LinearController`.
        center (Tensor, optional): ``[P]`` mean of the initial pseudo-inputs (default 0).
        spread (Tensor or float): std of the initial pseudo-inputs around ``center`` (default 1).
        lengthscales (Tensor or float): initial length scales (default 1).
        target_std (float): std of the initial pseudo-targets (default 0.1).
        noise_var (float): the fixed noise variance of the pseudo-GP (default ``0.01^2``).

    Examples:
        >>> ctrl = RBFController(5, 1, num_basis=10, max_action=10.0, seed=0)
        >>> ctrl(torch.zeros(3, 5, dtype=torch.float64)).shape
        torch.Size([3, 1])
    """

    def __init__(
        self,
        in_features: int,
        action_dim: int,
        num_basis: int = 50,
        *,
        max_action: float | Tensor | None = None,
        action_low: float | Tensor | None = None,
        action_high: float | Tensor | None = None,
        squash: str = "sin3",
        center: Tensor | None = None,
        spread: Tensor | float = 1.0,
        lengthscales: Tensor | float = 1.0,
        target_std: float = 0.1,
        noise_var: float = 1e-4,
        seed: int | None = None,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
    ) -> None:
        super().__init__(
            in_features, action_dim, max_action=max_action, action_low=action_low,
            action_high=action_high, squash=squash, dtype=dtype, device=device,
        )
        if num_basis < 1:
            raise ValueError(f"num_basis must be >= 1, got {num_basis}.")
        gen = torch.Generator().manual_seed(0 if seed is None else int(seed))
        center_t = torch.zeros(in_features, dtype=dtype) if center is None else torch.as_tensor(
            center, dtype=dtype).cpu()
        spread_t = torch.as_tensor(spread, dtype=dtype).expand(in_features)
        inputs = center_t + spread_t * torch.randn(num_basis, in_features, generator=gen,
                                                   dtype=dtype)
        targets = target_std * torch.randn(num_basis, action_dim, generator=gen, dtype=dtype)
        ell = torch.as_tensor(lengthscales, dtype=dtype).expand(action_dim, in_features)
        self.pseudo_inputs = nn.Parameter(inputs.to(device))
        self.pseudo_targets = nn.Parameter(targets.to(device))
        self.log_lengthscales = nn.Parameter(torch.log(ell).clone().to(device))
        self.noise_var = float(noise_var)
        self.num_basis = int(num_basis)
        self._beta_cache: Tensor | None = None

    @contextlib.contextmanager
    def cached_weights(self) -> Iterator[None]:
        """Compute the weights ``beta`` once for every call inside the block.

        A PILCO rollout calls the controller at every step with the same parameters; this
        saves one ``N x N`` Cholesky per step (and its backward). Gradients still flow.
        """
        self._beta_cache = self._beta()
        try:
            yield
        finally:
            self._beta_cache = None

    @property
    def lengthscales(self) -> Tensor:
        """``[A, P]``."""
        return self.log_lengthscales.exp()

    def _beta(self) -> Tensor:
        if self._beta_cache is not None:
            return self._beta_cache
        ell = self.lengthscales
        ones = torch.ones(self.action_dim, dtype=ell.dtype, device=ell.device)
        k = se_kernel(self.pseudo_inputs, self.pseudo_inputs, ell, ones)  # [A, N, N]
        eye = torch.eye(self.num_basis, dtype=ell.dtype, device=ell.device)
        chol = torch.linalg.cholesky(k + self.noise_var * eye)
        return torch.cholesky_solve(self.pseudo_targets.T.unsqueeze(-1), chol).squeeze(-1)

    def pre_action(self, x: Tensor) -> Tensor:
        ell = self.lengthscales
        ones = torch.ones(self.action_dim, dtype=ell.dtype, device=ell.device)
        flat = x.reshape(-1, self.in_features)
        k = se_kernel(flat, self.pseudo_inputs, ell, ones)  # [A, B, N]
        pre = torch.einsum("abn,an->ba", k, self._beta())
        return pre.reshape(*x.shape[:-1], self.action_dim)

    def pre_moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        ell = self.lengthscales
        ones = torch.ones(self.action_dim, dtype=ell.dtype, device=ell.device)
        return se_moment_match(self.pseudo_inputs, self._beta(), ell, ones, mean, cov)

