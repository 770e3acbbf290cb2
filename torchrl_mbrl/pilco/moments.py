"""Exact moment matching of squared-exponential (SE) GP means under a Gaussian input.

This is the analytic core of PILCO (Deisenroth & Rasmussen, 2011): for an input
``x ~ N(mean, cov)`` and ``E`` functions of the form

    f_a(x) = sum_i beta_a[i] * k_a(x, X_a[i]),
    k_a(x, x') = signal_var_a * exp(-(x - x')^T diag(lengthscales_a)^-2 (x - x') / 2),

it returns the exact mean ``E[f(x)]``, covariance ``Cov[f(x)]`` and input-output covariance
``Cov[x, f(x)]``. With ``iK`` it adds each GP's expected latent variance
``E_x[signal_var_a - k_a(x)^T iK_a k_a(x)]`` to the diagonal, i.e. the moments of the GP
*predictive* distribution of the latent function (model uncertainty included, observation noise
excluded). Without ``iK`` the functions are deterministic, which is PILCO's RBF controller.

The same code serves a full GP (``X`` = training inputs, ``iK = (K + noise I)^-1``) and a
FITC sparse GP (``X`` = pseudo-inputs, ``iK = Kuu^-1 - (Kuu + Kuf Lambda^-1 Kfu)^-1``).

Everything is vectorised over outputs and over the ``E (E + 1) / 2`` unordered output pairs; it
is differentiable by autograd in every argument (so also in the controller's pseudo-inputs,
weights and length scales).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = ["se_kernel", "se_moment_match"]


def se_kernel(x1: Tensor, x2: Tensor, lengthscales: Tensor, signal_var: Tensor) -> Tensor:
    """Batched ARD squared-exponential kernel, one kernel per output.

    Args:
        x1 (Tensor): `[n1, D]` or `[E, n1, D]`.
        x2 (Tensor): `[n2, D]` or `[E, n2, D]`.
        lengthscales (Tensor): `[E, D]` length scales (not squared).
        signal_var (Tensor): `[E]` signal variances.

    Returns:
        Tensor: `[E, n1, n2]` with ``K[a, i, j] = signal_var[a] exp(-|(x1_i - x2_j) / l_a|^2 / 2)``.

    Examples:
        >>> k = se_kernel(torch.zeros(3, 2), torch.ones(4, 2), torch.ones(5, 2), torch.ones(5))
        >>> k.shape
        torch.Size([5, 3, 4])
    """
    a = x1 / lengthscales[:, None, :]
    b = x2 / lengthscales[:, None, :]
    sq = (a * a).sum(-1)[:, :, None] + (b * b).sum(-1)[:, None, :] - 2.0 * a @ b.transpose(-1, -2)
    # The expanded square can dip below zero by roundoff for coincident points.
    return signal_var[:, None, None] * torch.exp(-0.5 * sq.clamp_min(0.0))


def _chol_prod_diag(chol: Tensor) -> Tensor:
    """``sqrt(det(B))`` from the Cholesky factor of ``B``: the product of its diagonal."""
    return torch.diagonal(chol, dim1=-2, dim2=-1).prod(-1)


def se_moment_match(
    inputs: Tensor,
    beta: Tensor,
    lengthscales: Tensor,
    signal_var: Tensor,
    mean: Tensor,
    cov: Tensor,
    iK: Tensor | None = None,
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of SE-kernel GP means under a Gaussian input ``N(mean, cov)``.

    ``f_a(x) = sum_i beta[a, i] k_a(x, inputs[a, i])`` with the SE kernel of :func:`se_kernel`.
    ``cov`` may be singular (e.g. a state-action covariance whose action block is a linear
    function of the state): no inverse of ``cov`` is ever formed.

    Args:
        inputs (Tensor): `[n, D]` (shared by all outputs) or `[E, n, D]` (one set per output):
            the training inputs of a full GP, the pseudo-inputs of a sparse GP or RBF controller.
        beta (Tensor): `[E, n]` weights: ``(K + noise I)^-1 y`` for a full GP.
        lengthscales (Tensor): `[E, D]` ARD length scales (not squared, not logs).
        signal_var (Tensor): `[E]` signal variances ``sf^2``.
        mean (Tensor): `[D]` input mean.
        cov (Tensor): `[D, D]` input covariance (symmetric positive semi-definite).
        iK (Tensor, optional): `[E, n, n]` the matrix of the latent variance
            ``var_a(x) = signal_var[a] - k_a(x)^T iK[a] k_a(x)``. When given, the expected
            latent variance is added to the diagonal of the output covariance (GP model
            uncertainty). ``None`` for a deterministic function (RBF controller).

    Returns:
        tuple[Tensor, Tensor, Tensor]:
        - ``M`` (Tensor): `[E]` ``E[f(x)]``.
        - ``S`` (Tensor): `[E, E]` ``Cov[f(x)]`` including cross-output terms (and the
          expected latent variances on the diagonal when ``iK`` is given). No observation noise.
        - ``C`` (Tensor): `[D, E]` ``Cov[x, f(x)]``, the plain input-output covariance. It is
          *not* premultiplied by ``cov^-1`` (PILCO's Matlab code returns ``cov^-1 C``); to chain
          a propagation step use ``C`` directly, e.g. ``Cov[x, x + f(x)] = cov + C``.

    Examples:
        >>> X = torch.randn(20, 3, dtype=torch.float64)
        >>> beta = torch.randn(2, 20, dtype=torch.float64)
        >>> ls = torch.ones(2, 3, dtype=torch.float64)
        >>> sf2 = torch.ones(2, dtype=torch.float64)
        >>> M, S, C = se_moment_match(X, beta, ls, sf2, torch.zeros(3, dtype=torch.float64),
        ...                           0.1 * torch.eye(3, dtype=torch.float64))
        >>> M.shape, S.shape, C.shape
        (torch.Size([2]), torch.Size([2, 2]), torch.Size([3, 2]))
    """
    if beta.dim() != 2:
        raise ValueError(f"beta must be [E, n], got shape {tuple(beta.shape)}")
    E, n = beta.shape
    D = mean.shape[-1]
    if mean.dim() != 1 or cov.shape != (D, D):
        raise ValueError(
            f"mean must be [D] and cov [D, D]; got {tuple(mean.shape)} and {tuple(cov.shape)}"
        )
    if inputs.dim() == 2:
        inputs = inputs.expand(E, n, D)
    if inputs.shape != (E, n, D) or lengthscales.shape != (E, D) or signal_var.shape != (E,):
        raise ValueError(
            "shape mismatch: expected inputs [n, D] or [E, n, D], lengthscales [E, D], "
            f"signal_var [E] with E={E}, n={n}, D={D}; got {tuple(inputs.shape)}, "
            f"{tuple(lengthscales.shape)}, {tuple(signal_var.shape)}"
        )
    eye = torch.eye(D, dtype=cov.dtype, device=cov.device)
    nu = inputs - mean  # [E, n, D]
    iell = 1.0 / lengthscales  # [E, D]

    # ---- mean and input-output covariance -------------------------------------------------
    # B_a = I + L_a^-1 S L_a^-1 is the symmetric form of (S Lambda_a^-1 + I); same determinant.
    B = eye + iell[:, :, None] * cov * iell[:, None, :]  # [E, D, D]
    LB = torch.linalg.cholesky(B)
    inp = nu * iell[:, None, :]  # [E, n, D]
    t = torch.cholesky_solve(inp.transpose(-1, -2), LB).transpose(-1, -2)  # inp B^-1
    c = signal_var / _chol_prod_diag(LB)  # [E]
    # lb[a, i] = beta[a, i] E[k_a(x, X_i)]
    lb = torch.exp(-0.5 * (inp * t).sum(-1)) * beta * c[:, None]  # [E, n]
    M = lb.sum(-1)
    # (S + Lambda)^-1 nu_i = L^-1 B^-1 L^-1 nu_i = iell * t_i,
    # so Cov[x, f_a] = S sum_i lb_i iell t_i.
    V = (t * lb[:, :, None]).sum(1) * iell  # [E, D]
    C = cov @ V.transpose(0, 1)  # [D, E]

    # ---- second moments over unordered output pairs -----------------------------------------
    # Diagonal pairs (a, a) first, so that Q[:E] is a view of the Q_aa the latent term needs.
    ia_off, ib_off = torch.triu_indices(E, E, offset=1, device=beta.device)
    ar = torch.arange(E, device=beta.device)
    ia, ib = torch.cat([ar, ia_off]), torch.cat([ar, ib_off])
    iell2 = iell * iell
    ii = nu * iell2[:, None, :]  # Lambda_a^-1 nu  [E, n, D]
    logk = torch.log(signal_var)[:, None] - 0.5 * (nu * ii).sum(-1)  # log k_a(X_i, mean)
    s = torch.sqrt(iell2[ia] + iell2[ib])  # (Lambda_a^-1 + Lambda_b^-1)^(1/2)  [P, D]
    Bab = eye + s[:, :, None] * cov * s[:, None, :]  # symmetric form of R_ab  [P, D, D]
    Lab = torch.linalg.cholesky(Bab)
    SL = cov * s[:, None, :]  # S Lambda'^(1/2)
    # T = R_ab^-1 S = (Lambda' + S^-1)^-1 by Woodbury, valid for singular S.
    T = cov - SL @ torch.cholesky_solve(SL.transpose(-1, -2), Lab)
    T = 0.5 * (T + T.transpose(-1, -2))
    iia, iib = ii[ia], ii[ib]  # [P, n, D]
    iaT = iia @ T
    # log Q_ab[i, j] = log k_a(X_i) + log k_b(X_j) + z^T T z / 2 - log sqrt|R_ab|
    # with z = Lambda_a^-1 nu_i + Lambda_b^-1 nu_j. Expanding z^T T z splits it into a row
    # term, a column term and a rank-D cross term; appending the row and column terms as two
    # extra columns makes the whole n x n exponent a single batched matmul (one memory pass).
    ra = logk[ia] + 0.5 * (iaT * iia).sum(-1) - torch.log(_chol_prod_diag(Lab))[:, None]
    rb = logk[ib] + 0.5 * ((iib @ T) * iib).sum(-1)  # [P, n]
    ones = torch.ones_like(ra)[:, :, None]
    left = torch.cat([iaT, ra[:, :, None], ones], -1)  # [P, n, D + 2]
    right = torch.cat([iib, ones, rb[:, :, None]], -1)
    # Diagonal and off-diagonal pairs as two tensors: slicing one big Q would cost a full
    # zero-filled [P, n, n] gradient in the backward pass.
    Qd = torch.exp(left[:E] @ right[:E].transpose(-1, -2))  # Q_aa  [E, n, n]
    Ebb = (beta[:, None, :] @ (Qd @ beta[:, :, None])).reshape(-1)  # E[f_a^2]  [E]
    if E > 1:
        Qo = torch.exp(left[E:] @ right[E:].transpose(-1, -2))  # Q_ab, a < b  [P - E, n, n]
        Ebb_off = (beta[ia_off, None, :] @ (Qo @ beta[ib_off, :, None])).reshape(-1)
        Ebb = torch.cat([Ebb, Ebb_off])

    S = torch.zeros(E, E, dtype=Ebb.dtype, device=Ebb.device).index_put((ia, ib), Ebb)
    S = S + S.transpose(0, 1) - torch.diag(torch.diagonal(S))
    S = S - M[:, None] * M[None, :]
    if iK is not None:
        if iK.shape != (E, n, n):
            raise ValueError(f"iK must be [E, n, n] = {(E, n, n)}, got {tuple(iK.shape)}")
        exp_latent_var = signal_var - (iK * Qd).sum((-1, -2))
        S = S + torch.diag(exp_latent_var)
    S = 0.5 * (S + S.transpose(0, 1))
    return M, S, C
