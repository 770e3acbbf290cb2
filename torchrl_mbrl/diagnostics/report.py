"""The per-run lens report: one figure per lens over a run, and a short ``lenses.md``.

:func:`report_run` reads a run directory's ``progress.json`` (PETS episodes, PILCO trials,
MBPO epochs alike), draws the rows' :data:`~torchrl_mbrl.diagnostics.lenses.LENS_KEYS` against
``env_steps`` and writes, into the same directory:

- ``lens_fidelity.png``: holdout vs fresh one-step NLL, the same for MSE, the open-loop
  RMSE along the executed trajectory (one line per horizon) and against the horizon (the
  first, middle and last row);
- ``lens_uncertainty.png``: coverage at 50 / 90 % with the nominal levels dashed, the
  calibration error, the sharpness and the error-rank correlation;
- ``lens_decision.png``: predicted vs realised return, the exploitation gap (dashed zero:
  an unbiased model), the off-support fraction (dashed: the 5 % an on-support query gives)
  and, for PETS, the chosen plans' whole-horizon predicted vs realised return;
- ``lenses.md``: one table per lens (a column per key, a row per logged row) and one line
  per lens naming each key's trend from its first to its last logged value.

``mbrl report RUN_DIR`` and ``python -m torchrl_mbrl.diagnostics.report RUN_DIR`` call it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_mbrl._common.serialization import atomic_write
from torchrl_mbrl.diagnostics.lenses import LENS_KEYS, LENS_PREFIXES
from torchrl_mbrl.diagnostics.probes import OPEN_LOOP_HORIZONS
from torchrl_mbrl.runs.run_dir import save_figure

__all__ = ["LENS_PANELS", "lens_trends", "load_rows", "main", "report_run"]

#: PETS's row keys of the chosen plans' whole-horizon returns (not lens keys; drawn and
#: tabled with the decision lens).
_PLAN_KEYS = ("plan_return_predicted", "plan_return_realised", "plan_return_gap")

#: Per lens, its panels: ``(title, keys drawn together, reference lines {label: y})``.
LENS_PANELS: dict[str, list[tuple[str, tuple[str, ...], dict[str, float]]]] = {
    "fidelity": [
        ("one-step NLL (standardised)",
         ("fidelity/holdout_nll", "fidelity/fresh_nll"), {}),
        ("one-step MSE (standardised)",
         ("fidelity/holdout_mse", "fidelity/fresh_mse"), {}),
        ("open-loop RMSE along the executed trajectory",
         tuple(f"fidelity/open_loop_rmse_h{h}" for h in OPEN_LOOP_HORIZONS), {}),
    ],
    "uncertainty": [
        ("coverage on fresh transitions",
         ("uncertainty/coverage_50", "uncertainty/coverage_90"),
         {"nominal 50 %": 0.5, "nominal 90 %": 0.9}),
        ("calibration error (0 = calibrated)", ("uncertainty/calibration_error",), {}),
        ("sharpness (mean predicted std)", ("uncertainty/sharpness",), {}),
        ("Spearman(epistemic spread, error)", ("uncertainty/error_rank_corr",), {"0": 0.0}),
    ],
    "decision": [
        ("return of what was executed",
         ("decision/predicted_return", "decision/realised_return"), {}),
        ("PETS: the chosen plans' H-step return (mean per step)",
         _PLAN_KEYS[:2], {}),
        ("exploitation gap (predicted - realised)",
         ("decision/exploitation_gap",), {"unbiased": 0.0}),
        ("off-support fraction", ("decision/off_support_fraction",),
         {"on support (5 %)": 0.05}),
    ],
}

#: The row keys that name a row, tried in order (PETS, PILCO, MBPO).
_ROW_LABELS = ("episode", "trial", "epoch")


def _finite(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(
        value
    )


def load_rows(run_dir: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """The rows of ``run_dir/progress.json``.

    Raises:
        FileNotFoundError: ``run_dir`` is not a directory, or has no ``progress.json``.
        ValueError: the file is not a JSON list of rows.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"{run_dir} is not a directory: pass a run directory.")
    path = run_dir / "progress.json"
    if not path.exists():
        raise FileNotFoundError(
            f"{run_dir} has no progress.json: not a run directory (mbrl train ALGO --out "
            f"{run_dir} writes one), or its run crashed before the first row."
        )
    rows = json.loads(path.read_text())
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        raise ValueError(f"{path} is not a list of rows (one JSON object per row).")
    return rows


def _has_lens_key(row: Mapping[str, Any]) -> bool:
    return any(k.startswith(p + "/") and _finite(v) for k, v in row.items()
               for p in LENS_PREFIXES)


def _keys_present(rows: Sequence[Mapping[str, Any]], lens: str) -> list[str]:
    present = {k for r in rows for k, v in r.items() if k.startswith(lens + "/") and _finite(v)}
    ordered = [k for k in LENS_KEYS if k in present]
    return ordered + sorted(present - set(ordered))


def _x_key(rows: Sequence[Mapping[str, Any]]) -> str | None:
    for key in ("env_steps", "timesteps", *_ROW_LABELS):
        if any(_finite(r.get(key)) for r in rows):
            return key
    return None


def _series(rows: Sequence[Mapping[str, Any]], key: str, x_key: str | None
            ) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for i, r in enumerate(rows):
        x = r.get(x_key) if x_key is not None else i
        if _finite(r.get(key)) and _finite(x):
            xs.append(float(x))
            ys.append(float(r[key]))
    return xs, ys


def _fmt(value: float) -> str:
    if value == 0 or 1e-3 <= abs(value) < 1e4:
        return f"{value:.3g}" if abs(value) < 1 else f"{value:.4g}"
    return f"{value:.2e}"


def lens_trends(rows: Sequence[Mapping[str, Any]], rel_tol: float = 0.05) -> dict[str, str]:
    """Per lens, one line naming each present key's trend from its first to its last value.

    A key "rose" or "fell" when the last value differs from the first by more than
    ``rel_tol`` of the larger magnitude, else it "stayed".

    Examples:
        >>> rows = [{"fidelity/fresh_mse": 0.41, "decision/exploitation_gap": 3.1},
        ...         {"fidelity/fresh_mse": 0.05, "decision/exploitation_gap": 25.4}]
        >>> lens_trends(rows)["fidelity"]
        'fidelity/fresh_mse fell 0.41 -> 0.05'
        >>> lens_trends(rows)["decision"]
        'decision/exploitation_gap rose 3.1 -> 25.4 (further from 0)'
    """
    out: dict[str, str] = {}
    for lens in LENS_PREFIXES:
        parts = []
        for key in _keys_present(rows, lens):
            _, ys = _series(rows, key, None)
            first, last = ys[0], ys[-1]
            if len(ys) == 1:
                parts.append(f"{key} {_fmt(first)} (one row)")
                continue
            if abs(last - first) <= rel_tol * max(abs(first), abs(last), 1e-12):
                word = "stayed"
            else:
                word = "rose" if last > first else "fell"
            note = ""
            if key == "decision/exploitation_gap" and word != "stayed":
                note = " (closer to 0)" if abs(last) < abs(first) else " (further from 0)"
            parts.append(f"{key} {word} {_fmt(first)} -> {_fmt(last)}{note}")
        out[lens] = "; ".join(parts) if parts else "no keys logged"
    return out


def _open_loop_profiles(rows: Sequence[Mapping[str, Any]]
                        ) -> list[tuple[str, list[int], list[float]]]:
    """The open-loop RMSE against the horizon for the first, middle and last row that has it:
    ``(label, horizons, rmse)`` each."""
    keyed = [(r, [h for h in OPEN_LOOP_HORIZONS
                  if _finite(r.get(f"fidelity/open_loop_rmse_h{h}"))]) for r in rows]
    keyed = [(r, hs) for r, hs in keyed if len(hs) >= 2]
    if not keyed:
        return []
    picks = dict.fromkeys([0, len(keyed) // 2, len(keyed) - 1])
    label_key = next((k for k in ("env_steps", *_ROW_LABELS) if k in keyed[0][0]), None)
    out = []
    for i in picks:
        r, hs = keyed[i]
        label = f"{label_key} {r[label_key]}" if label_key else f"row {i}"
        out.append((label, hs, [float(r[f"fidelity/open_loop_rmse_h{h}"]) for h in hs]))
    return out


def _draw(lens: str, rows: Sequence[Mapping[str, Any]], x_key: str | None, path: Path,
          title: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(t, [k for k in keys if _series(rows, k, x_key)[0]], refs)
              for t, keys, refs in LENS_PANELS[lens]]
    known = {k for _, keys, _ in LENS_PANELS[lens] for k in keys}
    others = [k for k in _keys_present(rows, lens) if k not in known]
    if others:
        panels.append(("other keys", others, {}))
    panels = [p for p in panels if p[1]]
    open_loop = _open_loop_profiles(rows) if lens == "fidelity" else []
    if open_loop:
        panels.append(("open-loop RMSE vs horizon", [], {}))
    ncols = min(len(panels), 2)
    nrows = math.ceil(len(panels) / ncols)
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 3.6 * nrows), dpi=100,
                             squeeze=False)
    for ax, (panel_title, keys, refs) in zip(axes.flat, panels):
        values: list[float] = []
        for key in keys:
            xs, ys = _series(rows, key, x_key)
            values += ys
            ax.plot(xs, ys, marker="o", markersize=3, label=key.split("/", 1)[-1])
        for label, horizons, ys in open_loop if not keys else ():
            values += ys
            ax.plot(horizons, ys, marker="o", markersize=3, label=label)
        for i, (label, y) in enumerate(refs.items()):
            ax.axhline(y, color="grey", linestyle=("--", ":")[i % 2], linewidth=1, label=label)
        if values and min(values) > 0 and max(values) / min(values) > 100:
            ax.set_yscale("log")  # e.g. open-loop errors spanning orders of magnitude
        ax.set_title(panel_title, fontsize=10)
        ax.set_xlabel((x_key or "row") if keys else "horizon (steps)")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    for ax in list(axes.flat)[len(panels):]:
        ax.set_visible(False)
    fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def _markdown(rows: Sequence[Mapping[str, Any]], run_dir: Path, x_key: str | None,
              figures: Mapping[str, Path]) -> str:
    label = next((k for k in _ROW_LABELS if any(k in r for r in rows)), None)
    lead = list(dict.fromkeys(k for k in (label, x_key) if k is not None))
    trends = lens_trends(rows)
    lines = [f"# Lenses of {run_dir.name}", "",
             f"Rows with lens keys: {len(rows)} (x axis: `{x_key or 'row'}`). The one-step "
             "numbers are in the model's standardised target units; the open-loop RMSE in the "
             "environment's; `decision/exploitation_gap` = predicted - realised return "
             "(positive: an optimistic model).", "", "## Trends (first -> last logged value)", ""]
    lines += [f"- **{lens}**: {trends[lens]}" for lens in LENS_PREFIXES]
    for lens in LENS_PREFIXES:
        keys = _keys_present(rows, lens)
        if not keys:
            continue
        lines += ["", f"## {lens}", ""]
        if lens in figures:
            lines += [f"![{lens}]({figures[lens].name})", ""]
        cols = lead + keys
        if lens == "decision":  # PETS's whole-horizon plan returns, where logged
            cols += [k for k in _PLAN_KEYS if any(_finite(r.get(k)) for r in rows)]
        lines.append("| " + " | ".join(k.split("/", 1)[-1] for k in cols) + " |")
        lines.append("|" + "---|" * len(cols))
        for r in rows:
            if not any(_finite(r.get(k)) for k in keys):
                continue
            cells = [_fmt(float(r[k])) if _finite(r.get(k)) else
                     (str(r[k]) if r.get(k) is not None else "") for k in cols]
            lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def report_run(run_dir: str | os.PathLike[str]) -> list[Path]:
    """Draw the three lenses over a run and write them into ``run_dir``.

    Args:
        run_dir (str or Path): a run directory of ``mbrl train pets|pilco|mbpo`` (anything
            with a ``progress.json`` whose rows carry lens keys).

    Returns:
        The written files: ``lens_fidelity.png``, ``lens_uncertainty.png``,
        ``lens_decision.png`` (a lens without any logged key gets no figure) and
        ``lenses.md``.

    Raises:
        FileNotFoundError: no such directory or no ``progress.json`` in it.
        ValueError: no row carries a lens key (a run from before the lenses, or one that
            never refit its model).

    Examples:
        >>> import json, tempfile
        >>> from pathlib import Path
        >>> d = Path(tempfile.mkdtemp())
        >>> rows = [{"episode": i, "env_steps": 100 * i, "fidelity/fresh_mse": 1.0 / i,
        ...          "uncertainty/coverage_90": 0.9, "decision/exploitation_gap": 2.0 * i}
        ...         for i in (1, 2, 3)]
        >>> _ = (d / "progress.json").write_text(json.dumps(rows))
        >>> [p.name for p in report_run(d)]
        ['lens_fidelity.png', 'lens_uncertainty.png', 'lens_decision.png', 'lenses.md']
    """
    run_dir = Path(run_dir)
    rows = [r for r in load_rows(run_dir) if _has_lens_key(r)]
    if not rows:
        raise ValueError(
            f"no row of {run_dir / 'progress.json'} carries a lens key "
            f"({', '.join(p + '/*' for p in LENS_PREFIXES)}): the run predates the lenses, or "
            "its model was never refit (PETS logs them from the first planned episode on)."
        )
    x_key = _x_key(rows)
    title_of = {"fidelity": "fidelity: is the prediction accurate?",
                "uncertainty": "uncertainty: does the spread mean something?",
                "decision": "decision: did model + planner pick good actions?"}
    figures: dict[str, Path] = {}
    for lens in LENS_PREFIXES:
        if _keys_present(rows, lens):
            figures[lens] = _draw(lens, rows, x_key, run_dir / f"lens_{lens}.png",
                                  f"{run_dir.name} - {title_of[lens]}")
    md = atomic_write(run_dir / "lenses.md", _markdown(rows, run_dir, x_key, figures))
    return [*figures.values(), md]


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m torchrl_mbrl.diagnostics.report RUN_DIR``: write the lens report; returns 0."""
    p = argparse.ArgumentParser(
        prog="python -m torchrl_mbrl.diagnostics.report",
        description="Draw a run's three lenses (fidelity, uncertainty, decision) from its "
                    "progress.json: lens_*.png and lenses.md in the run directory.",
    )
    p.add_argument("run_dir", help="a run directory (with progress.json)")
    args = p.parse_args(argv)
    try:
        paths = report_run(args.run_dir)
    except (FileNotFoundError, ValueError) as err:
        p.error(str(err))
    for path in paths:
        print(path)
    trends = lens_trends([r for r in load_rows(args.run_dir) if _has_lens_key(r)])
    for lens, line in trends.items():
        print(f"{lens}: {line}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
