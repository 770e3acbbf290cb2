"""Gaussian moment propagation for PILCO: trig augmentation and one state -> action -> state step.

PILCO approximates the state distribution at every step by a Gaussian ``N(mean, cov)`` and
pushes it through the controller and the GP dynamics with exact first and second moments,
then projects the result back onto a Gaussian (the reference text's caveat: the projection
repeats at every step and the rollout carries no temporal correlation of model uncertainty).

Angles enter the controller, the GP and the cost as ``(sin, cos)`` pairs. Their moments under
a Gaussian are exact (:func:`trig_moments`), and so is their covariance with any variable
that is jointly Gaussian with the angles (Stein's lemma: ``Cov[y, g(x)] = Cov[y, x] E[g'(x)]``).
For the step's other cross-covariances (state vs. action, state vs. increment) the augmented
state ``[x, sin, cos]`` is treated as jointly Gaussian, as in PILCO: ``Cov[x, f(q)]`` is
``Cov[x, q] Cov[q]^-1 Cov[q, f(q)]`` for the input ``q`` of ``f``.

All functions work on single (unbatched) Gaussians in any floating dtype; PILCO runs them
in float64.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Protocol

import torch
from torch import Tensor

__all__ = [
    "MomentMatcher",
    "augment_angles",
    "augmented_input_indices",
    "propagate",
    "solve_psd",
    "trig_moments",
]


class MomentMatcher(Protocol):
    """Has ``.moment_match(mean [D], cov [D, D]) -> (mean [E], cov [E, E], Cov[x, y] [D, E])``."""

    def moment_match(self, mean: Tensor, cov: Tensor) -> tuple[Tensor, Tensor, Tensor]: ...


def trig_moments(
    mean: Tensor, cov: Tensor, freqs: Tensor, phases: Tensor | None = None
) -> tuple[Tensor, Tensor, Tensor]:
    """Exact moments of the features ``f_l = sin(a_l^T x + phi_l)`` for ``x ~ N(mean, cov)``.

    Uses ``E[exp(i b^T x)] = exp(i b^T mean - b^T cov b / 2)`` for every feature and every
    sum/difference of two features' frequency vectors. ``cos`` is ``sin`` with phase
    ``pi / 2``; PILCO's squashings are sums of such features.

    Args:
        mean (Tensor): ``[K]``.
        cov (Tensor): ``[K, K]``.
        freqs (Tensor): the frequency vectors ``a_l`` as rows, ``[L, K]``.
        phases (Tensor, optional): ``[L]`` (zeros by default).

    Returns:
        ``(mean_f [L], cov_f [L, L], grad_f [K, L])`` where ``grad_f = E[d f / d x]^T``, so
        that ``Cov[y, f] = Cov[y, x] @ grad_f`` for any ``y`` jointly Gaussian with ``x``
        (in particular ``Cov[x, f] = cov @ grad_f``).

    Examples:
        >>> m, S = torch.zeros(1, dtype=torch.float64), torch.eye(1, dtype=torch.float64)
        >>> mf, Sf, G = trig_moments(m, S, torch.ones(1, 1, dtype=torch.float64),
        ...                          torch.tensor([math.pi / 2], dtype=torch.float64))
        >>> round(mf.item(), 4)  # E[cos x] = exp(-1/2)
        0.6065
    """
    if phases is None:
        phases = torch.zeros(freqs.shape[0], dtype=mean.dtype, device=mean.device)
    arg = freqs @ mean + phases  # [L]
    quad = freqs @ cov @ freqs.T  # [L, L]: a_l^T S a_r
    half_var = 0.5 * torch.diagonal(quad)  # [L]
    decay = torch.exp(-half_var)
    mean_f = decay * torch.sin(arg)
    exp_cos = decay * torch.cos(arg)
    # sin(a) sin(b) = (cos(a - b) - cos(a + b)) / 2, each term's Gaussian expectation exact.
    hv = half_var[:, None] + half_var[None, :]
    arg_minus = arg[:, None] - arg[None, :]
    arg_plus = arg[:, None] + arg[None, :]
    second = 0.5 * (torch.exp(-hv + quad) * torch.cos(arg_minus)
                    - torch.exp(-hv - quad) * torch.cos(arg_plus))
    cov_f = second - mean_f[:, None] * mean_f[None, :]
    cov_f = 0.5 * (cov_f + cov_f.T)
    grad_f = freqs.T * exp_cos[None, :]  # [K, L]
    return mean_f, cov_f, grad_f


def augment_angles(
    mean: Tensor, cov: Tensor, angle_dims: Sequence[int]
) -> tuple[Tensor, Tensor, Tensor]:
    """Moments of the augmented state ``z = [x, sin(x[angle_dims]), cos(x[angle_dims])]``.

    Args:
        mean (Tensor): ``[D]``.
        cov (Tensor): ``[D, D]``.
        angle_dims (sequence of int): the ``K`` angle indices of ``x``.

    Returns:
        ``(mean_z [D + 2K], cov_z [D + 2K, D + 2K], cross_cov [D, D + 2K])`` with
        ``cross_cov = Cov[x, z]`` (its first ``D`` columns are ``cov`` itself). All exact.

    Examples:
        >>> m = torch.tensor([0.0, math.pi], dtype=torch.float64)
        >>> S = 0.01 * torch.eye(2, dtype=torch.float64)
        >>> mz, Sz, C = augment_angles(m, S, [1])
        >>> mz.shape, Sz.shape, C.shape
        (torch.Size([4]), torch.Size([4, 4]), torch.Size([2, 4]))
    """
    angle_dims = list(angle_dims)
    if not angle_dims:
        return mean, cov, cov
    k = len(angle_dims)
    ang_mean = mean[angle_dims]
    ang_cov = cov[angle_dims][:, angle_dims]
    eye = torch.eye(k, dtype=mean.dtype, device=mean.device)
    freqs = torch.cat([eye, eye])  # sin rows then cos rows
    phases = torch.cat([torch.zeros(k), torch.full((k,), math.pi / 2)]).to(mean)
    mean_t, cov_t, grad_t = trig_moments(ang_mean, ang_cov, freqs, phases)
    cross_t = cov[:, angle_dims] @ grad_t  # [D, 2K], Stein's lemma: exact
    mean_z = torch.cat([mean, mean_t])
    cov_z = torch.cat(
        [torch.cat([cov, cross_t], dim=1), torch.cat([cross_t.T, cov_t], dim=1)], dim=0
    )
    return mean_z, cov_z, torch.cat([cov, cross_t], dim=1)


def augmented_input_indices(state_dim: int, angle_dims: Sequence[int]) -> list[int]:
    """Indices of ``[non-angle x, sin, cos]`` in the augmented ``z`` of :func:`augment_angles`.

    This is the layout of :meth:`torchrl_mbrl.envs.Task.obs_preprocess`: non-angle dims in
    order, then the sines, then the cosines. Controllers, GP inputs and costs read it.

    Examples:
        >>> augmented_input_indices(4, [2])
        [0, 1, 3, 4, 5]
    """
    angle_dims = list(angle_dims)
    keep = [i for i in range(state_dim) if i not in angle_dims]
    return keep + list(range(state_dim, state_dim + 2 * len(angle_dims)))


def solve_psd(cov: Tensor, rhs: Tensor, rel_jitter: float = 1e-9) -> Tensor:
    """``cov^-1 rhs`` for a (possibly near-singular) covariance, with a tiny relative jitter.

    The augmented covariances are close to singular when an angle is nearly certain (its
    ``sin`` and ``cos`` then vary together) or an action saturates, and their variances span
    many orders of magnitude (a tiny ``cos`` variance next to a large velocity variance).
    The solve therefore runs on the correlation matrix ``D^-1/2 cov D^-1/2`` with the jitter
    ``rel_jitter`` on its unit diagonal: finite, smooth for autograd, and scale-free.
    """
    n = cov.shape[-1]
    std = torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(torch.finfo(cov.dtype).tiny).sqrt()
    corr = cov / (std[:, None] * std[None, :])
    eye = torch.eye(n, dtype=cov.dtype, device=cov.device)
    scaled_rhs = rhs / std[:, None]
    chol, info = torch.linalg.cholesky_ex(corr + rel_jitter * eye)
    if int(info) != 0:
        # Not PD even with the jitter (rounding made it indefinite): a general solve.
        return torch.linalg.solve(corr + 1e-6 * eye, scaled_rhs) / std[:, None]
    return torch.cholesky_solve(scaled_rhs, chol) / std[:, None]


def propagate(
    mean: Tensor,
    cov: Tensor,
    controller: MomentMatcher,
    dynamics: MomentMatcher,
    angle_dims: Sequence[int] = (),
    augmented: tuple[Tensor, Tensor] | None = None,
) -> tuple[Tensor, Tensor, dict[str, Tensor]]:
    """One PILCO step: ``x_t ~ N(mean, cov)`` -> ``u_t = pi(z_t)`` -> ``x_{t+1} = x_t + Delta``.

    1. Augment ``x`` with ``sin``/``cos`` of its angles (exact moments, :func:`augment_angles`).
    2. The controller sees ``p = [non-angle x, sin, cos]`` and returns the action moments and
       ``Cov[p, u]``; ``Cov[z, u] = Cov[z, p] Cov[p]^-1 Cov[p, u]`` for the rest of ``z``.
    3. The GP sees ``q = [p, u]`` (jointly Gaussian by projection) and returns the increment's
       moments and ``Cov[q, Delta]``; ``Cov[x, Delta] = Cov[x, q] Cov[q]^-1 Cov[q, Delta]``.
    4. ``mean' = mean + E[Delta]``, ``cov' = cov + Cov[Delta] + Cov[x, Delta] + Cov[Delta, x]``.

    Args:
        mean (Tensor): ``[D]`` state mean.
        cov (Tensor): ``[D, D]`` state covariance.
        controller: ``.moment_match(mean [P], cov [P, P]) -> (mean_u [A], cov_u [A, A],
            Cov[p, u] [P, A])`` over ``p`` of size ``P = D + len(angle_dims)``.
        dynamics: ``.moment_match(mean [P + A], cov) -> (mean_delta [D], cov_delta [D, D],
            Cov[q, Delta] [P + A, D])`` (e.g. :class:`~torchrl_mbrl.pilco.GPDynamics`).
        angle_dims (sequence of int): angle indices of the state.
        augmented (tuple, optional): ``augment_angles(mean, cov, angle_dims)[:2]`` if the
            caller has it already (e.g. from the previous step's cost).

    Returns:
        ``(next_mean [D], next_cov [D, D], info)`` with ``info`` holding ``"action_mean"``
        ``[A]``, ``"action_cov"`` ``[A, A]``, ``"state_action_cov"`` (``Cov[x, u]``, ``[D, A]``),
        ``"delta_mean"``, ``"delta_cov"`` and ``"state_delta_cov"`` (``Cov[x, Delta]``, ``[D, D]``).

    Examples:
        >>> from torchrl_mbrl.pilco.controllers import LinearController
        >>> class Drift:  # Delta = 0.1 * u, a linear "model"
        ...     def moment_match(self, m, S):
        ...         J = torch.tensor([[0.0, 0.0, 0.1]], dtype=m.dtype)  # [D=1, P+A=3]
        ...         return J @ m, J @ S @ J.T, S @ J.T
        >>> ctrl = LinearController(2, 1, max_action=1.0)  # p = [sin, cos]
        >>> m, S = torch.zeros(1, dtype=torch.float64), torch.eye(1, dtype=torch.float64)
        >>> m1, S1, info = propagate(m, S, ctrl, Drift(), angle_dims=[0])
        >>> m1.shape, S1.shape
        (torch.Size([1]), torch.Size([1, 1]))
    """
    d = mean.shape[-1]
    if mean.shape != (d,) or cov.shape != (d, d):
        raise ValueError(
            f"propagate expects one Gaussian: mean [D] and cov [D, D]; got {tuple(mean.shape)} "
            f"and {tuple(cov.shape)}."
        )
    if augmented is None:
        mean_z, cov_z, _ = augment_angles(mean, cov, angle_dims)
    else:
        mean_z, cov_z = augmented
    p_idx = augmented_input_indices(d, angle_dims)
    mean_p, cov_p = mean_z[p_idx], cov_z[p_idx][:, p_idx]
    mean_u, cov_u, cov_pu = controller.moment_match(mean_p, cov_p)
    # Cov[z, u] through the Gaussian projection of z (exact for the p-block itself).
    cov_zu = cov_z[:, p_idx] @ solve_psd(cov_p, cov_pu)
    cov_zu[p_idx] = cov_pu
    n_z, n_a = mean_z.shape[0], mean_u.shape[0]
    mean_j = torch.cat([mean_z, mean_u])
    cov_j = torch.cat(
        [torch.cat([cov_z, cov_zu], dim=1), torch.cat([cov_zu.T, cov_u], dim=1)], dim=0
    )
    q_idx = p_idx + list(range(n_z, n_z + n_a))
    mean_q, cov_q = mean_j[q_idx], cov_j[q_idx][:, q_idx]
    mean_delta, cov_delta, cov_qd = dynamics.moment_match(mean_q, cov_q)
    cov_xd = cov_j[:d, q_idx] @ solve_psd(cov_q, cov_qd)  # [D, D]
    next_mean = mean + mean_delta
    next_cov = cov + cov_delta + cov_xd + cov_xd.T
    next_cov = 0.5 * (next_cov + next_cov.T)
    info = {
        "action_mean": mean_u,
        "action_cov": cov_u,
        "state_action_cov": cov_zu[:d],
        "delta_mean": mean_delta,
        "delta_cov": cov_delta,
        "state_delta_cov": cov_xd,
    }
    return next_mean, next_cov, info
