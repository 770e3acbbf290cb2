"""Diagnostics: the three lenses (fidelity, uncertainty, decision) and their per-run report."""

from torchrl_mbrl.diagnostics.lenses import (
    LENS_KEYS,
    LENS_PREFIXES,
    OPEN_LOOP_HORIZONS,
    decision_metrics,
    fidelity_metrics,
    lens_keys,
    model_lens_metrics,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
    rank_correlation,
    spread_score,
    uncertainty_metrics,
)
from torchrl_mbrl.diagnostics.report import LENS_PANELS, lens_trends, load_rows, report_run

__all__ = [
    "LENS_KEYS",
    "LENS_PANELS",
    "LENS_PREFIXES",
    "OPEN_LOOP_HORIZONS",
    "decision_metrics",
    "fidelity_metrics",
    "lens_keys",
    "lens_trends",
    "load_rows",
    "model_lens_metrics",
    "model_spread",
    "off_support_fraction",
    "open_loop_metrics",
    "rank_correlation",
    "report_run",
    "spread_score",
    "uncertainty_metrics",
]
