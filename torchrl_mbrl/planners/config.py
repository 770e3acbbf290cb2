"""The PETS planner's config: the one place where the planner's and CEM/iCEM's defaults live."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

import torch

from torchrl_mbrl._common.config import Config, option
from torchrl_mbrl._common.hardware import cpu_flags

__all__ = ["PlannerConfig", "native_bf16"]

_CPU_BF16_FLAGS = ("avx512_bf16", "amx_bf16")


def native_bf16(device: torch.device | str = "cpu", cpuinfo: str | None = None) -> bool:
    """Whether ``device`` multiplies bfloat16 matrices natively: a CUDA device that supports
    bf16, or a CPU whose flags list ``avx512_bf16`` or ``amx_bf16`` (elsewhere bf16 matmuls
    are emulated, ~25x slower than fp32 on an AVX2-only CPU).

    Args:
        device: the device the planner runs on.
        cpuinfo (str, optional): the text of ``/proc/cpuinfo`` (default: read it; a machine
            without it counts as not native).

    Examples:
        >>> native_bf16("cpu", cpuinfo="flags : fpu avx2 fma")
        False
        >>> native_bf16("cpu", cpuinfo="flags : fpu avx2 avx512f avx512_bf16")
        True
    """
    device = torch.device(device)
    if device.type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device.type != "cpu":
        return False
    flags = cpu_flags(cpuinfo)
    return any(flag in flags for flag in _CPU_BF16_FLAGS)


@dataclasses.dataclass
class PlannerConfig(Config):
    """Settings of :class:`~torchrl_mbrl.planners.PETSPlanner` and its CEM/iCEM optimiser.

    The defaults are the PETS paper's reference setting (Chua et al., 2018: horizon 15,
    5 CEM iterations, 350 candidates, top 35, 20 particles, TS∞, risk-neutral mean);
    ``PETSPlanner``, ``CEMOptimizer``, ``ICEMOptimizer`` and ``make_optimizer`` read their
    keyword defaults from here. CLI flags: ``--horizon``, ``--iters``, ``--candidates``,
    ``--top-candidates``, ``--particles``, ``--propagation``, ``--objective``, ``--optimizer``,
    ``--precision``, ...

    Examples:
        >>> cfg = PlannerConfig().replace(num_candidates=20, top_k=4, bf16=True)
        >>> kwargs = cfg.planner_kwargs()
        >>> kwargs["num_candidates"], kwargs["autocast_dtype"], "bf16" in kwargs
        (20, torch.bfloat16, False)
    """

    planning_horizon: int = option(15, flag="--horizon", help="planning horizon H (steps)")
    optim_steps: int = option(5, flag="--iters", help="CEM iterations per action")
    num_candidates: int = option(
        350, flag="--candidates",
        help="action sequences per CEM iteration (iCEM: of the first iteration)",
    )
    top_k: int = option(
        35, flag="--top-candidates",
        help="CEM top-k: candidates the proposal is refitted to (not the ensemble's --elites)",
    )
    num_particles: int = option(20, flag="--particles", help="state particles per candidate")
    propagation: Literal["tsinf", "ts1", "expectation"] = option(
        "tsinf", help="particle propagation: TS-inf (a member per particle), TS1, or the mean"
    )
    objective: Literal["mean", "mean_std", "cvar", "worst"] = option(
        "mean", help="score of a candidate over its particle returns (mean: PETS)"
    )
    optimizer: Literal["cem", "icem"] = option("cem", help="the action-sequence optimiser")
    alpha: float = option(0.1, help="CEM momentum: weight of the previous proposal")
    risk_coef: float = option(1.0, help="lambda of objective mean_std (mean - lambda * std)")
    cvar_level: float = option(0.1, help="tail fraction of objective cvar")
    epistemic_coef: float = option(
        0.0, help="<0 penalises, >0 rewards ensemble disagreement of returns (tsinf only)"
    )
    disagreement_coef: float = option(
        0.0,
        help="penalty on the ensemble's next-state disagreement along each candidate's mean "
             "trajectory (an explicit risk choice; 0 = PETS)",
    )
    init_std: float = option(0.5, help="initial proposal std (units of half the action range)")
    min_std: float = option(0.05, help="floor of the proposal std (same units)")
    return_mode: Literal["mean", "best"] | None = option(
        None, help="the planned sequence: CEM's smoothed mean or the best one (None: mean for "
                   "cem, best for icem)",
    )
    beta: float = option(2.0, help="iCEM colored-noise exponent")
    population_decay: float = option(1.25, help="iCEM population decay per iteration")
    keep_top_fraction: float = option(
        0.3, help="iCEM: fraction of the top candidates carried into the next population"
    )
    warm_start: bool = option(True, help="start each action's search from the previous plan")
    precision: Literal["fp32", "bf16", "auto"] = option(
        "fp32",
        help="compute precision of the ensemble's matmuls while planning; auto: bf16 where the "
        "device has native bf16 (AVX512-BF16/AMX CPUs, CUDA), fp32 elsewhere (PETS writes the "
        "choice into config.json)",
    )
    bf16: bool = option(False, help="same as --precision bf16 (kept for older configs)")
    planner_on_nonfinite: Literal["raise", "previous_plan"] = option(
        "raise", help="when every candidate scores NaN/inf: raise, or execute the previous plan"
    )

    def resolved_precision(self, device: torch.device | str = "cpu") -> str:
        """``"fp32"`` or ``"bf16"``: :attr:`precision` (or the older :attr:`bf16`), with
        ``"auto"`` decided by :func:`native_bf16` on ``device``."""
        if self.bf16 or self.precision == "bf16":
            return "bf16"
        if self.precision == "auto":
            return "bf16" if native_bf16(device) else "fp32"
        return "fp32"

    def planner_kwargs(self, device: torch.device | str = "cpu") -> dict[str, Any]:
        """Keyword arguments of :class:`~torchrl_mbrl.planners.PETSPlanner` (the precision
        on ``device`` becomes ``autocast_dtype``, ``planner_on_nonfinite`` its
        ``on_nonfinite``)."""
        bf16 = self.resolved_precision(device) == "bf16"
        kwargs = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        del kwargs["bf16"], kwargs["precision"]
        kwargs["autocast_dtype"] = torch.bfloat16 if bf16 else None
        kwargs["on_nonfinite"] = kwargs.pop("planner_on_nonfinite")
        return kwargs
