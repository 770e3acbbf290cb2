"""Diagnostics: the three lenses (fidelity, uncertainty, decision), their probes and report."""

from torchrl_mbrl.diagnostics.lenses import (
    LENS_KEYS,
    LENS_PREFIXES,
    DecisionEvidence,
    decision_metrics,
    fidelity_metrics,
    lens_keys,
    lens_row,
    model_lens_metrics,
    rank_correlation,
    uncertainty_metrics,
)
from torchrl_mbrl.diagnostics.probes import (
    OPEN_LOOP_HORIZONS,
    FreshPrediction,
    LensModel,
    fresh_prediction,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
    path_open_loop_metrics,
    pooled_open_loop_metrics,
    spread_score,
)
from torchrl_mbrl.diagnostics.report import LENS_PANELS, lens_trends, load_rows, report_run

__all__ = [
    "LENS_KEYS",
    "LENS_PANELS",
    "LENS_PREFIXES",
    "OPEN_LOOP_HORIZONS",
    "DecisionEvidence",
    "FreshPrediction",
    "LensModel",
    "decision_metrics",
    "fidelity_metrics",
    "fresh_prediction",
    "lens_keys",
    "lens_row",
    "lens_trends",
    "load_rows",
    "model_lens_metrics",
    "model_spread",
    "off_support_fraction",
    "open_loop_metrics",
    "path_open_loop_metrics",
    "pooled_open_loop_metrics",
    "rank_correlation",
    "report_run",
    "spread_score",
    "uncertainty_metrics",
]
