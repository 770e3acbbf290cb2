"""Scores of action-sequence candidates from their particle returns: risk-neutral and risk-aware.

PETS ranks a candidate by the arithmetic mean of its particle returns: a risk-neutral Monte
Carlo estimate of expected return under the ensemble's predictive distribution. The other
objectives here are explicit, separate choices (mean minus a multiple of the spread, CVaR,
worst case, and an epistemic penalty or bonus); none of them is "PETS with uncertainty".
"""

from __future__ import annotations

import math

import torch

__all__ = ["OBJECTIVES", "ParticleObjective", "sanitize_scores"]

OBJECTIVES = ("mean", "mean_std", "cvar", "worst")


def sanitize_scores(scores: torch.Tensor) -> torch.Tensor:
    """``scores`` with every NaN/inf/-inf replaced by ``-inf`` so that it ranks last.

    ``torch.topk`` and ``torch.sort`` order NaN above every number, so a candidate whose
    model rollout blew up would otherwise become the elite. ``+inf`` is as suspicious as NaN
    (a diverged rollout, not a great plan), so it ranks last too.
    """
    return torch.where(torch.isfinite(scores), scores, torch.full_like(scores, -math.inf))


class ParticleObjective:
    """Aggregates the particle returns of each candidate into one score (higher is better).

    Args:
        kind (str): one of

            - ``"mean"``: the particle mean (PETS; risk-neutral).
            - ``"mean_std"``: mean minus ``risk_coef`` times the particle standard deviation
              (a negative ``risk_coef`` is risk-seeking).
            - ``"cvar"``: conditional value at risk, the mean of the worst
              ``ceil(cvar_level * P)`` particle returns.
            - ``"worst"``: the minimum particle return.

    Keyword Args:
        risk_coef (float): the multiple of the standard deviation in ``"mean_std"``.
        cvar_level (float): the tail fraction in ``(0, 1]`` for ``"cvar"``.
        epistemic_coef (float): coefficient of an epistemic term added to any ``kind``: the
            standard deviation, across ensemble members, of the member-wise mean particle
            return (needs the particles' member ids, i.e. TS∞ propagation). Negative values
            penalise ensemble disagreement, positive values are an exploration bonus; ``0``
            (default) leaves it out. It is in return units, so the coefficient is unitless.

    A candidate with any non-finite particle return scores ``-inf``: NaN candidates never win.

    Examples:
        >>> obj = ParticleObjective("cvar", cvar_level=0.5)
        >>> returns = torch.tensor([[1.0, 2.0, 3.0, 10.0], [4.0, 4.0, 4.0, 4.0]])  # [N=2, P=4]
        >>> obj(returns)
        tensor([1.5000, 4.0000])
        >>> ParticleObjective("mean")(returns)
        tensor([4., 4.])
    """

    def __init__(
        self,
        kind: str = "mean",
        *,
        risk_coef: float = 1.0,
        cvar_level: float = 0.1,
        epistemic_coef: float = 0.0,
    ) -> None:
        if kind not in OBJECTIVES:
            raise ValueError(f"objective must be one of {OBJECTIVES}, got {kind!r}.")
        if not 0.0 < cvar_level <= 1.0:
            raise ValueError(f"cvar_level must be in (0, 1], got {cvar_level}.")
        for name, value in (("risk_coef", risk_coef), ("epistemic_coef", epistemic_coef)):
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value}.")
        self.kind = kind
        self.risk_coef = float(risk_coef)
        self.cvar_level = float(cvar_level)
        self.epistemic_coef = float(epistemic_coef)

    @property
    def needs_members(self) -> bool:
        """Whether the score needs each particle's ensemble member (the epistemic term)."""
        return self.epistemic_coef != 0.0

    def __call__(self, returns: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """Scores ``[..., N]`` of particle returns ``returns`` ``[..., N, P]``.

        Args:
            returns (Tensor): ``[..., N, P]``, the return of each of the ``P`` particles of
                each of the ``N`` candidates.
            members (LongTensor, optional): ``[P]`` or ``[..., N, P]``, the ensemble member
                that propagated each particle (held fixed over the horizon). Needed only when
                ``epistemic_coef != 0``.
        """
        finite = torch.isfinite(returns).all(dim=-1)
        # Compute on a NaN-free copy so that reductions (sort, std) stay well defined; the
        # non-finite candidates are sent to -inf at the end.
        clean = torch.where(torch.isfinite(returns), returns, torch.zeros_like(returns))
        num_particles = clean.shape[-1]
        if self.kind == "mean":
            score = clean.mean(dim=-1)
        elif self.kind == "mean_std":
            score = clean.mean(dim=-1) - self.risk_coef * clean.std(dim=-1, correction=0)
        elif self.kind == "cvar":
            tail = max(1, math.ceil(self.cvar_level * num_particles - 1e-9))
            score = clean.topk(tail, dim=-1, largest=False).values.mean(dim=-1)
        else:  # worst
            score = clean.min(dim=-1).values
        if self.epistemic_coef != 0.0:
            if members is None:
                raise ValueError(
                    "epistemic_coef != 0 needs the particles' member ids (use "
                    "propagation='tsinf', where each particle keeps one ensemble member)."
                )
            score = score + self.epistemic_coef * member_return_spread(clean, members)
        return torch.where(finite, score, torch.full_like(score, -math.inf))

    def __repr__(self) -> str:
        return (
            f"ParticleObjective(kind={self.kind!r}, risk_coef={self.risk_coef}, "
            f"cvar_level={self.cvar_level}, epistemic_coef={self.epistemic_coef})"
        )


def member_return_spread(returns: torch.Tensor, members: torch.Tensor) -> torch.Tensor:
    """Std across ensemble members of the member-wise mean particle return, ``[..., N]``.

    Args:
        returns (Tensor): ``[..., N, P]`` particle returns.
        members (LongTensor): ``[P]`` or broadcastable to ``returns``: member id per particle.
    """
    members = members.expand_as(returns)
    ids = torch.unique(members)
    if ids.numel() < 2:
        return torch.zeros(returns.shape[:-1], dtype=returns.dtype, device=returns.device)
    onehot = (members.unsqueeze(-1) == ids).to(returns.dtype)  # [..., N, P, M]
    counts = onehot.sum(dim=-2)  # [..., N, M]
    sums = (returns.unsqueeze(-1) * onehot).sum(dim=-2)
    present = counts > 0
    means = sums / counts.clamp_min(1.0)
    n_present = present.to(returns.dtype).sum(dim=-1).clamp_min(1.0)
    centre = (means * present).sum(dim=-1, keepdim=True) / n_present.unsqueeze(-1)
    var = (((means - centre) ** 2) * present).sum(dim=-1) / n_present
    return var.sqrt()
