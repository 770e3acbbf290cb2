"""Sampling-based optimisers over action sequences: CEM (as in PETS) and iCEM, as objects.

:class:`~torchrl_mbrl.planners.PETSPlanner` is handed one (as mbrl-lib's
``TrajectoryOptimizer`` is): every optimiser is a :class:`TrajectoryOptimizer` with one
:meth:`~TrajectoryOptimizer.optimize`, and :func:`make_optimizer` builds one by name. Both
work in normalised action units ``[-1, 1]`` (the planner maps them to the env's bounds) and
maximise a batched score function ``score_fn(u [B, N, H, A]) -> [B, N]``.
Samples always lie inside the bounds: Gaussian draws are mapped through the truncated
normal's inverse CDF (a Gaussian copula, so iCEM's temporally correlated noise keeps its
correlation), never clipped onto the bounds.
"""

from __future__ import annotations

import abc
import dataclasses
import math
import warnings
from collections.abc import Callable
from typing import Any, ClassVar

import torch

from torchrl_mbrl.planners.config import PlannerConfig
from torchrl_mbrl.planners.objectives import sanitize_scores

_CFG = PlannerConfig()  # the keyword defaults (the PETS paper's) live there

__all__ = [
    "OPTIMIZERS",
    "CEMOptimizer",
    "ICEMOptimizer",
    "OptimResult",
    "TrajectoryOptimizer",
    "colored_noise",
    "make_optimizer",
    "truncated_normal",
]

#: The optimisers :func:`make_optimizer` (and ``PETSPlanner(optimizer=<name>)``) builds.
OPTIMIZERS = ("cem", "icem")

ScoreFn = Callable[[torch.Tensor], torch.Tensor]


def truncated_normal(
    mean: torch.Tensor,
    std: torch.Tensor,
    z: torch.Tensor,
    low: float = -1.0,
    high: float = 1.0,
) -> torch.Tensor:
    """Map standard-normal draws ``z`` to draws of ``N(mean, std)`` truncated to ``[low, high]``.

    Args:
        mean (Tensor): broadcastable to ``z``; expected inside ``[low, high]``.
        std (Tensor): broadcastable to ``z``, positive.
        z (Tensor): standard-normal draws (white or temporally correlated).
        low (float): lower bound.
        high (float): upper bound.

    Returns:
        Tensor of ``z``'s shape and ``mean``'s dtype, inside ``[low, high]``.

    Examples:
        >>> z = torch.randn(1000, generator=torch.Generator().manual_seed(0))
        >>> x = truncated_normal(torch.tensor(0.9), torch.tensor(0.5), z)
        >>> bool(x.min() >= -1.0 and x.max() <= 1.0)
        True
    """
    dtype = mean.dtype
    # float64 for the CDF algebra: ndtri(1 - tiny) in float32 loses the upper tail.
    m, s, z64 = mean.double(), std.double(), z.double()
    cdf_low = torch.special.ndtr((low - m) / s)
    cdf_high = torch.special.ndtr((high - m) / s)
    u = cdf_low + torch.special.ndtr(z64) * (cdf_high - cdf_low)
    u = u.clamp(1e-12, 1.0 - 1e-12)
    x = m + s * torch.special.ndtri(u)
    return x.clamp(low, high).to(dtype)


def colored_noise(
    beta: float,
    shape: tuple[int, ...],
    *,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """Gaussian noise with power spectrum ``~ 1 / f**beta`` along dim ``-2`` (time).

    ``beta = 0`` is white noise; larger ``beta`` gives smoother action sequences (iCEM uses
    2 to 4 for most tasks). Each sequence is scaled to unit marginal variance.

    Args:
        beta (float): the spectral exponent, ``>= 0``.
        shape (tuple of int): ``(..., H, A)``.

    Keyword Args:
        generator (torch.Generator, optional): source of randomness.
        device (torch.device or str, optional): of the result.
        dtype (torch.dtype, optional): of the result.

    Returns:
        Tensor ``shape``.

    Examples:
        >>> g = torch.Generator().manual_seed(0)
        >>> colored_noise(2.0, (4, 15, 1), generator=g).shape
        torch.Size([4, 15, 1])
    """
    *lead, horizon, adim = shape
    if beta == 0.0 or horizon < 2:
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    freqs = torch.fft.rfftfreq(horizon, device=device, dtype=torch.float64)
    freqs[0] = 1.0 / horizon  # the lowest resolvable frequency stands in for DC
    amp = freqs.pow(-beta / 2.0)
    nf = freqs.numel()
    re = torch.randn((*lead, nf, adim), generator=generator, device=device, dtype=torch.float64)
    im = torch.randn((*lead, nf, adim), generator=generator, device=device, dtype=torch.float64)
    im[..., 0, :] = 0.0  # DC term is real
    if horizon % 2 == 0:
        im[..., -1, :] = 0.0  # so is the Nyquist term
    spectrum = torch.complex(re, im) * amp[:, None]
    x = torch.fft.irfft(spectrum, n=horizon, dim=-2)
    # Exact marginal variance of x_t (the same for every t): x_t = (X_0 + 2 sum_k Re(X_k
    # e^{i w_k t}) + X_nyq (-1)^t) / H with independent real/imag parts of variance amp_k^2.
    weights = torch.full((nf,), 4.0, dtype=torch.float64, device=device)
    weights[0] = 1.0
    if horizon % 2 == 0:
        weights[-1] = 1.0
    var = (weights * amp.pow(2)).sum() / horizon**2
    return (x / var.sqrt()).to(dtype)


@dataclasses.dataclass
class OptimResult:
    """What an optimiser call found (normalised action units).

    Attributes:
        mean (Tensor): ``[B, H, A]`` the final (momentum-smoothed) proposal mean.
        std (Tensor): ``[B, H, A]`` the final proposal std.
        best (Tensor): ``[B, H, A]`` the best sequence scored during the call.
        best_score (Tensor): ``[B]`` its score (``-inf`` if every candidate was non-finite).
        top_candidates (Tensor): ``[B, K, H, A]`` the last iteration's ``top_k`` candidates
            (for iCEM's carry-over). CEM's "elites"; renamed so they are not confused with
            the ensemble's elite members.
        solution (Tensor): ``[B, H, A]`` what the optimiser returns (``mean`` or ``best``).
        num_evaluated (int): candidate sequences scored per batch row.
        top_score_mean (Tensor): ``[B]`` mean finite score of the final top candidates (a
            diagnostic; NaN where none was finite).
    """

    mean: torch.Tensor
    std: torch.Tensor
    best: torch.Tensor
    best_score: torch.Tensor
    top_candidates: torch.Tensor
    solution: torch.Tensor
    num_evaluated: int
    top_score_mean: torch.Tensor

    @property
    def elites(self) -> torch.Tensor:
        """Deprecated alias of :attr:`top_candidates`."""
        warnings.warn("OptimResult.elites is deprecated; use top_candidates.", DeprecationWarning,
                      stacklevel=2)
        return self.top_candidates

    @property
    def elite_score_mean(self) -> torch.Tensor:
        """Deprecated alias of :attr:`top_score_mean`."""
        warnings.warn("OptimResult.elite_score_mean is deprecated; use top_score_mean.",
                      DeprecationWarning, stacklevel=2)
        return self.top_score_mean


class TrajectoryOptimizer(abc.ABC):
    """What :class:`~torchrl_mbrl.planners.PETSPlanner` asks of an action-sequence optimiser.

    An optimiser maximises a batched score over sequences ``[H, A]`` in normalised units
    ``[-1, 1]``, ``B`` independent problems at once, in one :meth:`optimize` call. Between
    calls the planner keeps the previous call's top candidates; an optimiser that reuses
    them (iCEM) says how in :meth:`carry_over` and :meth:`restart_carry_over`.

    Attributes:
        name (str): the optimiser's name (``PETSPlanner.settings()["optimizer"]``).
        action_dim (int): ``A``.
        horizon (int): ``H``.
        init_std (float): the proposal std each call starts from (normalised units).
        generator (torch.Generator, optional): every draw goes through it; a planner handed
            an optimiser without one sets its own.
    """

    name: ClassVar[str]
    action_dim: int
    horizon: int
    init_std: float
    generator: torch.Generator | None

    @abc.abstractmethod
    def optimize(
        self,
        score_fn: ScoreFn,
        init_mean: torch.Tensor,
        init_std: torch.Tensor | None = None,
        prev_top: torch.Tensor | None = None,
    ) -> OptimResult:
        """Maximise ``score_fn`` (``u [B, N, H, A] -> [B, N]``) from ``init_mean`` ``[B, H, A]``;
        ``prev_top`` ``[B, K, H, A]`` is :meth:`carry_over`'s output (or ``None``)."""

    @abc.abstractmethod
    def settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-friendly) that rebuild this optimiser."""

    @abc.abstractmethod
    def evaluations_per_call(self) -> int:
        """Candidate sequences scored per call and batch row."""

    def carry_over(self, top: torch.Tensor) -> torch.Tensor | None:
        """The previous call's top candidates ``[B, K, H, A]`` made ready to join this call
        (``prev_top`` of :meth:`optimize`); ``None`` (default): nothing is carried over."""
        del top
        return None

    def restart_carry_over(self, top: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """``top`` ``[B, K, H, A]`` with the rows flagged in bool ``rows`` ``[B]`` (episode
        starts) replaced by fresh ones; default: unchanged (nothing is carried over)."""
        del rows
        return top


class CEMOptimizer(TrajectoryOptimizer):
    """The cross-entropy method as used by PETS, over ``[B]`` independent problems at once.

    Each iteration draws ``num_candidates`` sequences from a diagonal Gaussian truncated to
    ``[-1, 1]``, scores them, keeps the ``top_k`` best ("top candidates"; CEM's elites, not
    the ensemble's elite members) and moves the proposal towards their mean and std with
    momentum: ``mean <- alpha * mean + (1 - alpha) * top_mean`` (likewise for the std,
    floored at ``min_std``). Non-finite scores rank last.

    Args:
        action_dim (int): ``A``.
        horizon (int): ``H``.

    Keyword Args:
        num_candidates (int): population per iteration.
        top_k (int): number of top candidates refitted to, ``1 <= top_k <= num_candidates``.
        optim_steps (int): iterations per call.
        alpha (float): momentum in ``[0, 1)``: weight of the previous proposal.
        init_std (float): proposal std at the start of each call (normalised units; ``0.5``
            is a quarter of the action range, as in PETS).
        min_std (float): floor on the proposal std.
        return_mode (str): ``"mean"`` (PETS: the smoothed mean) or ``"best"`` (the best
            sequence scored in this call).
        generator (torch.Generator, optional): all draws go through it.
        device: where the samples are drawn.

    Examples:
        >>> opt = CEMOptimizer(1, 5, num_candidates=64, top_k=8, optim_steps=4,
        ...                    generator=torch.Generator().manual_seed(0))
        >>> target = torch.full((5, 1), 0.3)
        >>> score = lambda u: -((u - target) ** 2).sum((-1, -2))   # u: [B, N, H, A]
        >>> res = opt.optimize(score, torch.zeros(1, 5, 1))
        >>> res.solution.shape, bool((res.solution - 0.3).abs().max() < 0.1)
        (torch.Size([1, 5, 1]), True)
    """

    name = "cem"

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        *,
        num_candidates: int = _CFG.num_candidates,
        top_k: int = _CFG.top_k,
        optim_steps: int = _CFG.optim_steps,
        alpha: float = _CFG.alpha,
        init_std: float = _CFG.init_std,
        min_std: float = _CFG.min_std,
        return_mode: str = "mean",
        generator: torch.Generator | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if action_dim < 1 or horizon < 1:
            raise ValueError(f"action_dim and horizon must be >= 1, got {action_dim}, {horizon}.")
        if optim_steps < 1:
            raise ValueError(f"optim_steps must be >= 1, got {optim_steps}.")
        if not 1 <= top_k <= num_candidates:
            raise ValueError(
                f"need 1 <= top_k <= num_candidates, got top_k={top_k}, "
                f"num_candidates={num_candidates}."
            )
        if not 0.0 <= alpha < 1.0:
            raise ValueError(f"alpha (momentum) must be in [0, 1), got {alpha}.")
        if not 0.0 < min_std <= init_std:
            raise ValueError(f"need 0 < min_std <= init_std, got {min_std}, {init_std}.")
        if return_mode not in ("mean", "best"):
            raise ValueError(f"return_mode must be 'mean' or 'best', got {return_mode!r}.")
        self.action_dim, self.horizon = int(action_dim), int(horizon)
        self.num_candidates, self.top_k, self.optim_steps = num_candidates, top_k, optim_steps
        self.alpha, self.init_std, self.min_std = float(alpha), float(init_std), float(min_std)
        self.return_mode = return_mode
        self.generator = generator
        self.device = torch.device(device) if device is not None else None

    # -- sampling ---------------------------------------------------------------------------
    def _noise(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device):
        return torch.randn(shape, generator=self.generator, device=device, dtype=dtype)

    def sample(self, mean: torch.Tensor, std: torch.Tensor, n: int) -> torch.Tensor:
        """``n`` sequences per batch row from the proposal, inside ``[-1, 1]``.

        Args:
            mean (Tensor): ``[B, H, A]``.
            std (Tensor): ``[B, H, A]``.
            n (int): sequences per row.

        Returns:
            Tensor ``[B, n, H, A]`` (the optimiser's noise: white for CEM, colored for iCEM).
        """
        b = mean.shape[0]
        z = self._noise((b, n, self.horizon, self.action_dim), mean.dtype, mean.device)
        return truncated_normal(mean.unsqueeze(1), std.unsqueeze(1), z)

    def _refit(
        self,
        mean: torch.Tensor,
        std: torch.Tensor,
        top: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        top_mean = top.mean(dim=1)
        # correction=0: well defined for top_k = 1 (torchrl's CEMPlanner yields NaN there).
        top_std = top.std(dim=1, correction=0)
        mean = self.alpha * mean + (1.0 - self.alpha) * top_mean
        std = (self.alpha * std + (1.0 - self.alpha) * top_std).clamp_min(self.min_std)
        return mean.clamp(-1.0, 1.0), std

    @staticmethod
    def _select(
        candidates: torch.Tensor, scores: torch.Tensor, k: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        scores = sanitize_scores(scores)
        top = scores.topk(k, dim=1)
        idx = top.indices[..., None, None].expand(-1, -1, *candidates.shape[2:])
        return candidates.gather(1, idx), top.values

    def _score(self, score_fn: ScoreFn, candidates: torch.Tensor) -> torch.Tensor:
        scores = score_fn(candidates)
        if scores.shape != candidates.shape[:2]:
            raise ValueError(
                f"score_fn must return scores of shape [B, N] = {tuple(candidates.shape[:2])}, "
                f"got {tuple(scores.shape)}."
            )
        return scores

    def _check_init(self, init_mean: torch.Tensor) -> None:
        if init_mean.dim() != 3 or init_mean.shape[1:] != (self.horizon, self.action_dim):
            raise ValueError(
                f"init_mean must be [B, H={self.horizon}, A={self.action_dim}], "
                f"got {tuple(init_mean.shape)}."
            )

    @staticmethod
    def _track_best(
        best: torch.Tensor,
        best_score: torch.Tensor,
        top: torch.Tensor,
        top_scores: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        better = top_scores[:, 0] > best_score
        best = torch.where(better[:, None, None], top[:, 0], best)
        return best, torch.where(better, top_scores[:, 0], best_score)

    # -- the loop ---------------------------------------------------------------------------
    def optimize(
        self,
        score_fn: ScoreFn,
        init_mean: torch.Tensor,
        init_std: torch.Tensor | None = None,
        prev_top: torch.Tensor | None = None,
        **deprecated: torch.Tensor | None,
    ) -> OptimResult:
        """Maximise ``score_fn`` starting from ``init_mean``.

        Args:
            score_fn (Callable): ``u [B, N, H, A] -> scores [B, N]`` (higher is better).
            init_mean (Tensor): ``[B, H, A]`` in ``[-1, 1]`` (e.g. the shifted last plan).
            init_std (Tensor, optional): ``[B, H, A]``; defaults to ``init_std`` everywhere.
            prev_top (Tensor, optional): ignored by CEM (iCEM's carried-over top candidates;
                ``prev_elites`` is its deprecated name).

        Returns:
            :class:`OptimResult`.
        """
        del prev_top
        _renamed(deprecated, "prev_elites", "prev_top")
        self._check_init(init_mean)
        mean = init_mean.clamp(-1.0, 1.0)
        std = torch.full_like(mean, self.init_std) if init_std is None else init_std
        best = mean.clone()
        best_score = torch.full(mean.shape[:1], -math.inf, dtype=mean.dtype, device=mean.device)
        top = top_scores = None
        for _ in range(self.optim_steps):
            candidates = self.sample(mean, std, self.num_candidates)
            top, top_scores = self._select(
                candidates, self._score(score_fn, candidates), self.top_k
            )
            best, best_score = self._track_best(best, best_score, top, top_scores)
            mean, std = self._refit(mean, std, top)
        assert top is not None and top_scores is not None
        return OptimResult(
            mean=mean,
            std=std,
            best=best,
            best_score=best_score,
            top_candidates=top,
            solution=mean if self.return_mode == "mean" else best,
            num_evaluated=self.num_candidates * self.optim_steps,
            top_score_mean=_finite_mean(top_scores),
        )

    def evaluations_per_call(self) -> int:
        """Candidate sequences scored per call and batch row."""
        return self.num_candidates * self.optim_steps

    def settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-friendly) that rebuild this optimiser."""
        return dict(
            planning_horizon=self.horizon,
            optim_steps=self.optim_steps,
            num_candidates=self.num_candidates,
            top_k=self.top_k,
            alpha=self.alpha,
            init_std=self.init_std,
            min_std=self.min_std,
            return_mode=self.return_mode,
        )


class ICEMOptimizer(CEMOptimizer):
    """Improved CEM (Pinneri et al., 2020): same interface as :class:`CEMOptimizer`, plus

    - colored-noise sampling with exponent ``beta`` (smoother, temporally correlated
      action sequences);
    - population decay: iteration ``i`` draws ``max(num_candidates * decay**-i, 2 * top_k)``
      new candidates;
    - carry-over of top candidates (the paper's "elites"): a ``keep_top_fraction`` of the
      previous iteration's top candidates joins the next population, and the same fraction
      of the previous *time step's* final ones (shifted one step, see
      :meth:`shift_top_candidates`) joins the first one;
    - the proposal mean joins the last iteration's population;
    - ``return_mode="best"`` (default): the best sequence found is executed.

    Keyword Args:
        beta (float): colored-noise exponent (``0`` = white noise).
        population_decay (float): ``>= 1``.
        keep_top_fraction (float): in ``[0, 1]`` (``keep_elites_fraction`` is its deprecated
            name).
        **kwargs (Any): as for :class:`CEMOptimizer`.

    Examples:
        >>> opt = ICEMOptimizer(1, 5, num_candidates=64, top_k=8, optim_steps=3,
        ...                     generator=torch.Generator().manual_seed(0))
        >>> score = lambda u: -(u - 0.3).pow(2).sum((-1, -2))
        >>> res = opt.optimize(score, torch.zeros(2, 5, 1))
        >>> res.solution.shape, res.num_evaluated < 64 * 3
        (torch.Size([2, 5, 1]), True)
    """

    name = "icem"

    def __init__(
        self,
        action_dim: int,
        horizon: int,
        *,
        beta: float = _CFG.beta,
        population_decay: float = _CFG.population_decay,
        keep_top_fraction: float = _CFG.keep_top_fraction,
        return_mode: str = "best",
        **kwargs,
    ) -> None:
        old = kwargs.pop("keep_elites_fraction", None)
        if old is not None:
            _renamed({"keep_elites_fraction": old}, "keep_elites_fraction", "keep_top_fraction")
            keep_top_fraction = old
        super().__init__(action_dim, horizon, return_mode=return_mode, **kwargs)
        if beta < 0:
            raise ValueError(f"beta (colored-noise exponent) must be >= 0, got {beta}.")
        if population_decay < 1.0:
            raise ValueError(f"population_decay must be >= 1, got {population_decay}.")
        if not 0.0 <= keep_top_fraction <= 1.0:
            raise ValueError(f"keep_top_fraction must be in [0, 1], got {keep_top_fraction}.")
        self.beta = float(beta)
        self.population_decay = float(population_decay)
        self.keep_top_fraction = float(keep_top_fraction)

    @property
    def num_kept(self) -> int:
        """Top candidates carried over into the next population."""
        return round(self.keep_top_fraction * self.top_k)

    def population(self, iteration: int) -> int:
        """New samples drawn at ``iteration`` (0-based)."""
        n = int(self.num_candidates * self.population_decay ** (-iteration))
        return max(n, 2 * self.top_k)

    def _noise(self, shape: tuple[int, ...], dtype: torch.dtype, device: torch.device):
        return colored_noise(self.beta, shape, generator=self.generator, device=device, dtype=dtype)

    def shift_top_candidates(self, top: torch.Tensor) -> torch.Tensor:
        """Top candidates ``[B, K, H, A]`` of the previous time step, shifted one step forward;
        the new last step is drawn from the initial proposal (centre of the bounds)."""
        centre = torch.zeros_like(top[:, 0])
        tail = self.sample(centre, torch.full_like(centre, self.init_std), top.shape[1])
        return torch.cat([top[:, :, 1:], tail[:, :, -1:]], dim=2)

    def carry_over(self, top: torch.Tensor) -> torch.Tensor:
        """The previous time step's top candidates, shifted (:meth:`shift_top_candidates`)."""
        return self.shift_top_candidates(top)

    def restart_carry_over(self, top: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Rows at an episode start get fresh draws from the initial proposal (centre of the
        bounds, ``init_std``) instead of the previous episode's top candidates."""
        centre = torch.zeros_like(top[:, 0])
        fresh = self.sample(centre, torch.full_like(centre, self.init_std), top.shape[1])
        return torch.where(rows[:, None, None, None], fresh, top)

    def settings(self) -> dict[str, Any]:
        """The constructor settings (JSON-friendly) that rebuild this optimiser."""
        return dict(
            super().settings(),
            beta=self.beta,
            population_decay=self.population_decay,
            keep_top_fraction=self.keep_top_fraction,
        )

    def shift_elites(self, elites: torch.Tensor) -> torch.Tensor:
        """Deprecated alias of :meth:`shift_top_candidates`."""
        _renamed({"shift_elites": elites}, "shift_elites", "shift_top_candidates")
        return self.shift_top_candidates(elites)

    def optimize(
        self,
        score_fn: ScoreFn,
        init_mean: torch.Tensor,
        init_std: torch.Tensor | None = None,
        prev_top: torch.Tensor | None = None,
        **deprecated: torch.Tensor | None,
    ) -> OptimResult:
        """Maximise ``score_fn``; ``prev_top`` ``[B, K', H, A]`` are the previous time step's
        top candidates, already shifted (:meth:`shift_top_candidates`; ``prev_elites`` is the
        deprecated name)."""
        old = _renamed(deprecated, "prev_elites", "prev_top")
        prev_top = old if prev_top is None else prev_top
        self._check_init(init_mean)
        mean = init_mean.clamp(-1.0, 1.0)
        std = torch.full_like(mean, self.init_std) if init_std is None else init_std
        best = mean.clone()
        best_score = torch.full(mean.shape[:1], -math.inf, dtype=mean.dtype, device=mean.device)
        kept = None
        if prev_top is not None and self.num_kept > 0:
            kept = prev_top[:, : self.num_kept].to(mean.dtype)
        evaluated = 0
        top = top_scores = None
        for i in range(self.optim_steps):
            parts = [self.sample(mean, std, self.population(i))]
            if kept is not None:
                parts.append(kept)
            if i == self.optim_steps - 1:
                parts.append(mean.unsqueeze(1))
            candidates = torch.cat(parts, dim=1)
            evaluated += candidates.shape[1]
            k = min(self.top_k, candidates.shape[1])
            top, top_scores = self._select(candidates, self._score(score_fn, candidates), k)
            best, best_score = self._track_best(best, best_score, top, top_scores)
            mean, std = self._refit(mean, std, top)
            kept = top[:, : self.num_kept] if self.num_kept > 0 else None
        assert top is not None and top_scores is not None
        return OptimResult(
            mean=mean,
            std=std,
            best=best,
            best_score=best_score,
            top_candidates=top,
            solution=mean if self.return_mode == "mean" else best,
            num_evaluated=evaluated,
            top_score_mean=_finite_mean(top_scores),
        )

    def evaluations_per_call(self) -> int:
        """Candidate sequences scored per call and batch row (with carried-over ones)."""
        kept = self.num_kept
        return sum(self.population(i) + kept for i in range(self.optim_steps)) + 1


def make_optimizer(
    name: str,
    action_dim: int,
    planning_horizon: int = _CFG.planning_horizon,
    *,
    optim_steps: int = _CFG.optim_steps,
    num_candidates: int = _CFG.num_candidates,
    top_k: int = _CFG.top_k,
    alpha: float = _CFG.alpha,
    init_std: float = _CFG.init_std,
    min_std: float = _CFG.min_std,
    return_mode: str | None = _CFG.return_mode,
    beta: float = _CFG.beta,
    population_decay: float = _CFG.population_decay,
    keep_top_fraction: float = _CFG.keep_top_fraction,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
) -> TrajectoryOptimizer:
    """The optimiser ``name`` (one of :data:`OPTIMIZERS`) from flat settings.

    The settings are :class:`~torchrl_mbrl.planners.PlannerConfig`'s (its defaults are these);
    iCEM's ``beta``, ``population_decay`` and ``keep_top_fraction`` are ignored by CEM.
    ``return_mode=None`` is each optimiser's own default (``"mean"`` for CEM, ``"best"`` for
    iCEM).

    Examples:
        >>> opt = make_optimizer("icem", 1, 5, num_candidates=16, top_k=4)
        >>> type(opt).__name__, opt.return_mode, opt.settings()["planning_horizon"]
        ('ICEMOptimizer', 'best', 5)
    """
    if name not in OPTIMIZERS:
        raise ValueError(f"optimizer must be 'cem' or 'icem', got {name!r}.")
    common = dict(
        num_candidates=num_candidates,
        top_k=top_k,
        optim_steps=optim_steps,
        alpha=alpha,
        init_std=init_std,
        min_std=min_std,
        generator=generator,
        device=device,
    )
    if name == "cem":
        return CEMOptimizer(action_dim, planning_horizon, return_mode=return_mode or "mean",
                            **common)
    return ICEMOptimizer(
        action_dim,
        planning_horizon,
        return_mode=return_mode or "best",
        beta=beta,
        population_decay=population_decay,
        keep_top_fraction=keep_top_fraction,
        **common,
    )


def _renamed(given: dict, old: str, new: str) -> object:
    # The value passed under a deprecated name (with a DeprecationWarning), else None.
    unknown = set(given) - {old}
    if unknown:
        raise TypeError(f"unexpected keyword argument(s) {sorted(unknown)}")
    if old not in given:
        return None
    warnings.warn(f"{old!r} is deprecated; use {new!r} (CEM's top candidates, not the "
                  "ensemble's elite members).", DeprecationWarning, stacklevel=3)
    return given[old]


def _finite_mean(scores: torch.Tensor) -> torch.Tensor:
    finite = torch.isfinite(scores)
    total = torch.where(finite, scores, torch.zeros_like(scores)).sum(dim=1)
    count = finite.sum(dim=1)
    return torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, math.nan))
