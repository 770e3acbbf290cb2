"""``mbrl report SWEEP_DIR``: per-group statistics over seeds, with bootstrap CIs, and curves.

One row per (algorithm, env, setting) group: final and best return, the suite's target
(reached by how many seeds, when), wall and CPU time per trial, each as the mean over seeds
with a 95 % percentile-bootstrap confidence interval; the success rate with a Wilson score
interval (a bootstrap of 3 of 3 successes would collapse to [1, 1]). Written to
``summary.csv`` and ``report.md``; ``curves.png`` draws mean +- CI per group on a shared
env-step axis, one panel per env (baselines dashed in the same panel). Published anchors of
the suite are shown beside ours with their source.
"""

from __future__ import annotations

import csv
import json
import math
import os
import platform
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_mbrl.sweep.spec import ALGORITHMS, Anchor, Suite, Target, TrialSpec

__all__ = ["bootstrap_ci", "report_cli", "trial_stats", "wilson_ci", "write_report"]

CONFIDENCE = 0.95


def bootstrap_ci(
    values: Sequence[float],
    *,
    confidence: float = CONFIDENCE,
    n_resamples: int = 10_000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """Mean of ``values`` and its percentile-bootstrap confidence interval.

    ``scipy.stats.bootstrap`` (``method="percentile"``) with a seeded generator, so the same
    values give the same interval. One value, or identical values, give a zero-width interval;
    no value gives NaNs.

    Examples:
        >>> bootstrap_ci([1.0, 2.0, 3.0])  # doctest: +ELLIPSIS
        (2.0, 1.0, 3.0)
        >>> bootstrap_ci([5.0])
        (5.0, 5.0, 5.0)
    """
    x = np.asarray([v for v in values if v is not None and math.isfinite(v)], dtype=float)
    if x.size == 0:
        return math.nan, math.nan, math.nan
    mean = float(x.mean())
    if x.size == 1 or np.all(x == x[0]):
        return mean, mean, mean
    from scipy.stats import bootstrap

    res = bootstrap(
        (x,), np.mean, confidence_level=confidence, n_resamples=n_resamples,
        method="percentile", rng=np.random.default_rng(seed),
    )
    return mean, float(res.confidence_interval.low), float(res.confidence_interval.high)


def wilson_ci(successes: int, n: int, *, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Wilson score interval of a success rate ``successes / n`` (scipy's ``binomtest``).

    Examples:
        >>> [round(v, 3) for v in wilson_ci(3, 3)]
        [0.439, 1.0]
    """
    if n == 0:
        return math.nan, math.nan
    from scipy.stats import binomtest

    ci = binomtest(int(successes), int(n)).proportion_ci(confidence, method="wilson")
    return float(ci.low), float(ci.high)


# -- per trial ------------------------------------------------------------------------------
def budget_of(algo: str, rows: Sequence[Mapping[str, Any]]) -> list[float]:
    """Each row's position on the algorithm's budget axis: planned episodes (PETS: random
    episodes are 0), trials (PILCO: 0 = the random rollouts) or env steps (MBPO/SAC)."""
    if algo == "pets":
        out, planned = [], 0
        for r in rows:
            if not r.get("random"):
                planned += 1
                out.append(float(planned))
            else:
                out.append(0.0)
        return out
    key = ALGORITHMS[algo].budget_key
    return [float(r.get(key) or 0) for r in rows]


def _num(value: Any) -> float | None:
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, (int, float)) and math.isfinite(value):
        return float(value)
    return None


def is_finished(spec: TrialSpec, rows: Sequence[Mapping[str, Any]]) -> bool:
    """Whether the trial's rows cover its whole budget (or PILCO stopped at its success)."""
    if not rows:
        return False
    config = spec.config()
    algo = ALGORITHMS[spec.algo]
    total = float(getattr(config, algo.budget_field))
    done = max(budget_of(spec.algo, rows))
    if spec.algo == "pilco" and config.stop_on_success and any(
            r.get("success") is True and r.get("policy") == "pilco" for r in rows):
        return True
    return done >= total


def trial_stats(spec: TrialSpec, rows: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """One trial's numbers: final / best return, target reached (and where), times, and
    ``finished`` (:func:`is_finished`)."""
    budget = budget_of(spec.algo, rows)
    returns = [_num(r.get("return")) for r in rows]
    valid = [v for v in returns if v is not None]
    last = rows[-1] if rows else {}
    out: dict[str, Any] = {
        "trial_id": spec.trial_id, "algo": spec.algo, "env": spec.env, "setting": spec.setting,
        "seed": spec.seed, "rows": len(rows), "finished": is_finished(spec, rows),
        "budget_done": max(budget) if budget else 0.0,
        "env_steps": _num(last.get("env_steps")),
        "final_return": valid[-1] if valid else None,
        "best_return": max(valid) if valid else None,
        "wall_time_s": _num(last.get("wall_time_s")), "cpu_time_s": _num(last.get("cpu_time_s")),
        "target_value": None, "reached": None, "reached_budget": None, "reached_env_steps": None,
    }
    target = spec.target
    if target is None:
        return out
    # the random phase (PETS random episodes, PILCO's trial 0) is not the learner's
    scored = [(b, r) for b, r in zip(budget, rows)
              if not (spec.algo in ("pets", "pilco") and b == 0)]
    if target.within is not None:
        scored = [(b, r) for b, r in scored if b <= target.within]
    if target.window is not None:
        lo, hi = target.window
        vals = [_num(r.get(target.key)) for b, r in scored if lo <= b <= hi]
        vals = [v for v in vals if v is not None]
        out["target_value"] = float(np.mean(vals)) if vals else None
        out["reached"] = bool(vals) and float(np.mean(vals)) >= target.threshold
        return out
    out["reached"] = False
    for b, r in scored:
        v = _num(r.get(target.key))
        if v is not None and v >= target.threshold:
            out.update(reached=True, reached_budget=b, reached_env_steps=_num(r.get("env_steps")))
            break
    return out


def value_at(rows: Sequence[Mapping[str, Any]], env_steps: float, key: str = "return"
             ) -> float | None:
    """``key`` of the last row at or before ``env_steps`` (None before the first row)."""
    sel = [_num(r.get(key)) for r in rows
           if _num(r.get("env_steps")) is not None and r["env_steps"] <= env_steps]
    sel = [v for v in sel if v is not None]
    return sel[-1] if sel else None


# -- the sweep ------------------------------------------------------------------------------
def load_sweep(sweep_dir: str | os.PathLike[str]
               ) -> tuple[dict[str, Any], list[tuple[TrialSpec, list[dict[str, Any]]]]]:
    """The sweep's ``sweep.json`` and each trial with its run directory's rows (a trial that
    has not written a row yet has none)."""
    sweep_dir = Path(sweep_dir)
    meta = json.loads((sweep_dir / "sweep.json").read_text())
    suite = Suite.from_dict(meta["suite"])
    trials = []
    for spec in suite.trials:
        progress = sweep_dir / "runs" / spec.trial_id / "progress.json"
        rows = json.loads(progress.read_text()) if progress.exists() else []
        trials.append((spec, rows))
    return meta, trials


def _fmt(mean: float | None, lo: float | None = None, hi: float | None = None,
         digits: int = 1) -> str:
    if mean is None or (isinstance(mean, float) and math.isnan(mean)):
        return "n/a"
    text = f"{mean:.{digits}f}"
    if lo is not None and hi is not None and not math.isnan(lo) and (lo != hi or lo != mean):
        text += f" [{lo:.{digits}f}, {hi:.{digits}f}]"
    return text


def group_stats(stats: Sequence[Mapping[str, Any]], target: Target | None) -> dict[str, Any]:
    """The mean and 95 % CI over seeds of each trial number of one group."""
    out: dict[str, Any] = {"n_seeds": len(stats), "seeds": " ".join(str(s["seed"]) for s in stats)}
    for key in ("final_return", "best_return", "target_value", "reached_budget",
                "reached_env_steps", "wall_time_s", "cpu_time_s", "env_steps", "budget_done"):
        vals = [s[key] for s in stats if s.get(key) is not None]
        mean, lo, hi = bootstrap_ci(vals)
        out[f"{key}_mean"], out[f"{key}_lo"], out[f"{key}_hi"] = mean, lo, hi
        out[f"{key}_n"] = len(vals)
    if target is not None:
        k = sum(1 for s in stats if s.get("reached"))
        lo, hi = wilson_ci(k, len(stats))
        out.update(target=target.describe(), success_k=k,
                   success_rate=k / len(stats) if stats else None, success_lo=lo, success_hi=hi)
    else:
        out.update(target="", success_k=None, success_rate=None, success_lo=None,
                   success_hi=None)
    return out


def _groups(trials: Sequence[tuple[TrialSpec, list[dict[str, Any]]]]
            ) -> dict[tuple[str, str, str], list[tuple[TrialSpec, list[dict[str, Any]]]]]:
    groups: dict[tuple[str, str, str], list[tuple[TrialSpec, list[dict[str, Any]]]]] = {}
    for spec, rows in trials:
        groups.setdefault(spec.group, []).append((spec, rows))
    return groups


def plot_curves(trials: Sequence[tuple[TrialSpec, list[dict[str, Any]]]],
                path: str | os.PathLike[str], *, title: str = "") -> Path:
    """Mean return +- 95 % bootstrap CI per group against env steps, one panel per env.

    Each seed's curve is its rows' ``return`` as a step function of ``env_steps``; at each
    env step the mean and CI are over the seeds whose run covers it. Baselines (``sac``)
    are dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchrl_mbrl.runs.run_dir import save_figure

    groups = _groups(trials)
    envs = list(dict.fromkeys(g[1] for g in groups))
    cols = min(2, len(envs)) or 1
    nrows = max(1, math.ceil(len(envs) / cols))
    fig, axes = plt.subplots(nrows, cols, figsize=(6.5 * cols, 4.2 * nrows), dpi=100,
                             squeeze=False)
    for ax, env in zip(axes.flat, envs):
        for (algo, genv, setting), members in groups.items():
            if genv != env:
                continue
            curves = []
            for _, rows in members:
                pts = [(float(r["env_steps"]), float(r["return"])) for r in rows
                       if _num(r.get("env_steps")) is not None and _num(r.get("return"))
                       is not None]
                if pts:
                    curves.append(pts)
            if not curves:
                continue
            grid = sorted({x for c in curves for x, _ in c})
            means, los, his = [], [], []
            for x in grid:
                vals = [next(v for xx, v in reversed(c) if xx <= x) for c in curves
                        if c[0][0] <= x <= c[-1][0]]
                m, lo, hi = bootstrap_ci(vals)
                means.append(m)
                los.append(lo)
                his.append(hi)
            short = setting if len(setting) <= 32 else setting[:29] + "..."
            label = f"{algo} ({short}, n={len(curves)})" if setting != "preset" else \
                f"{algo} (n={len(curves)})"
            line = ax.plot(grid, means, marker=".", label=label,
                           linestyle="--" if algo == "sac" else "-")[0]
            ax.fill_between(grid, los, his, alpha=0.2, color=line.get_color())
        ax.set_title(env)
        ax.set_xlabel("env steps")
        ax.set_ylabel("return: mean, 95% CI over seeds")
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    for ax in list(axes.flat)[len(envs):]:
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return save_figure(fig, path)


def _anchor_rows(anchors: Sequence[Anchor],
                 groups: Mapping[tuple[str, str, str], list[tuple[TrialSpec, list[dict]]]]
                 ) -> list[dict[str, Any]]:
    out = []
    for a in anchors:
        for (algo, env, setting), members in groups.items():
            if algo != a.algo or env != a.env:
                continue
            if a.env_steps is None:
                vals = [_num(rows[-1].get(a.key)) if rows else None for _, rows in members]
            else:
                vals = [value_at(rows, a.env_steps, a.key) for _, rows in members]
            vals = [v for v in vals if v is not None]
            mean, lo, hi = bootstrap_ci(vals)
            out.append({"algo": algo, "env": env, "setting": setting, "key": a.key,
                        "env_steps": a.env_steps, "published": a.value, "source": a.source,
                        "note": a.note, "ours_mean": mean, "ours_lo": lo, "ours_hi": hi,
                        "ours_n": len(vals)})
    return out


def write_report(sweep_dir: str | os.PathLike[str]) -> dict[str, Path]:
    """Write ``summary.csv``, ``report.md`` and ``curves.png`` into the sweep directory."""
    from torchrl_mbrl._common.serialization import atomic_open, atomic_write

    sweep_dir = Path(sweep_dir)
    meta, trials = load_sweep(sweep_dir)
    suite = Suite.from_dict(meta["suite"])
    groups = _groups(trials)
    per_trial = {spec.trial_id: trial_stats(spec, rows) for spec, rows in trials}
    summary = []
    for (algo, env, setting), members in groups.items():
        # only finished trials enter the statistics (a sweep cut short, or still running)
        stats = [per_trial[s.trial_id] for s, _ in members if per_trial[s.trial_id]["finished"]]
        g = {"algo": algo, "env": env, "setting": setting,
             "budget_unit": ALGORITHMS[algo].budget_key,
             "trials": len(members), "finished": len(stats),
             **group_stats(stats, members[0][0].target)}
        summary.append(g)
    keys = list(dict.fromkeys(k for g in summary for k in g))
    csv_path = sweep_dir / "summary.csv"
    with atomic_open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        for g in summary:
            w.writerow({k: ("" if g.get(k) is None else g.get(k)) for k in keys})
    anchors = _anchor_rows(suite.anchors, _groups(
        [(spec, rows) for spec, rows in trials if per_trial[spec.trial_id]["finished"]]))
    png = plot_curves([(spec, rows) for spec, rows in trials
                       if per_trial[spec.trial_id]["finished"]],
                      sweep_dir / "curves.png", title=f"sweep {suite.name} (finished trials)")

    opts = meta.get("options", {})
    lines = [
        f"# Sweep `{suite.name}`", "",
        suite.description, "",
        f"- created {meta.get('created', '?')}; options: " + ", ".join(
            f"{k}={v}" for k, v in opts.items()),
        f"- report machine: {platform.machine()} {platform.processor() or ''}, "
        f"{os.cpu_count()} CPUs, Python {platform.python_version()}",
        f"- {sum(1 for s in per_trial.values() if s['finished'])} of {len(trials)} trials "
        f"finished ({sum(1 for _, r in trials if r)} have rows); the statistics are over the "
        "finished trials of each group: mean and 95 % percentile-bootstrap CI over seeds "
        "(10,000 resamples, seeded); success rate with a Wilson 95 % interval. Budget: planned "
        "episodes (PETS), trials (PILCO), env steps (MBPO, SAC).", "",
        "| algo | env | setting | finished | seeds | final return | best return | target | "
        "reached (seeds) | success rate [95 % CI] | budget to target | target value | wall s / "
        "trial | CPU s / trial |",
        "|" + "---|" * 14,
    ]
    for g in summary:
        none = g["success_k"] is None or not g["n_seeds"]
        rate = "" if none else (
            f"{g['success_rate']:.2f} [{g['success_lo']:.2f}, {g['success_hi']:.2f}]")
        reached = "" if none else f"{g['success_k']}/{g['n_seeds']}"
        to_target = "" if not g["reached_budget_n"] else (
            _fmt(g["reached_budget_mean"], g["reached_budget_lo"], g["reached_budget_hi"])
            + f" (n={g['reached_budget_n']})")
        tv = "" if not g["target_value_n"] else _fmt(
            g["target_value_mean"], g["target_value_lo"], g["target_value_hi"])
        lines.append("| " + " | ".join([
            g["algo"], f"`{g['env']}`", g["setting"], f"{g['finished']}/{g['trials']}",
            g["seeds"] or "-",
            _fmt(g["final_return_mean"], g["final_return_lo"], g["final_return_hi"]),
            _fmt(g["best_return_mean"], g["best_return_lo"], g["best_return_hi"]),
            g["target"], reached, rate, to_target, tv,
            _fmt(g["wall_time_s_mean"], g["wall_time_s_lo"], g["wall_time_s_hi"], 0),
            _fmt(g["cpu_time_s_mean"], g["cpu_time_s_lo"], g["cpu_time_s_hi"], 0),
        ]) + " |")
    if anchors:
        lines += ["", "## Published anchors", "",
                  "| algo | env | setting | at env steps | published | ours (mean [95 % CI]) "
                  "| source |", "|" + "---|" * 7]
        for a in anchors:
            at = "end of run" if a["env_steps"] is None else f"{a['env_steps']:,}"
            ours = _fmt(a["ours_mean"], a["ours_lo"], a["ours_hi"]) + f" (n={a['ours_n']})"
            note = f" ({a['note']})" if a["note"] else ""
            lines.append(f"| {a['algo']} | `{a['env']}` | {a['setting']} | {at} | "
                         f"{a['published']:g} | {ours} | {a['source']}{note} |")
    lines += ["", "## Trials", "",
              "| trial | seed | finished | rows | budget done | env steps | final return | best "
              "return | reached at (budget / env steps) | target value | wall s | CPU s |",
              "|" + "---|" * 12]
    for spec, _ in trials:
        s = per_trial[spec.trial_id]
        at = "-" if not s["rows"] else "" if s["reached"] is None else (
            "no" if not s["reached"] else
            ("yes" if s["reached_budget"] is None else
             f"{s['reached_budget']:g} / {s['reached_env_steps']:g}"))
        lines.append("| " + " | ".join([
            spec.trial_id, str(spec.seed), "yes" if s["finished"] else "no", str(s["rows"]),
            _fmt(s["budget_done"], digits=0),
            _fmt(s["env_steps"], digits=0), _fmt(s["final_return"]), _fmt(s["best_return"]),
            at, _fmt(s["target_value"]), _fmt(s["wall_time_s"], digits=0),
            _fmt(s["cpu_time_s"], digits=0),
        ]) + " |")
    lines += ["", "![curves](curves.png)", ""]
    md = atomic_write(sweep_dir / "report.md", "\n".join(lines))
    return {"summary_csv": csv_path, "report_md": md, "curves_png": png}


def report_cli(argv: Sequence[str] | None = None) -> int:
    """``mbrl report PATH``: a sweep directory's report, or a single run's (issue 17)."""
    import argparse

    p = argparse.ArgumentParser(
        prog="mbrl report",
        description="Write summary.csv, report.md and curves.png of a sweep directory (mean "
        "and 95 % bootstrap CI over seeds per group); for a single run directory, its "
        "per-run report.",
    )
    p.add_argument("path", help="a sweep directory (has sweep.json) or a run directory")
    args = p.parse_args(list(argv) if argv is not None else [])
    path = Path(args.path)
    if (path / "sweep.json").exists():
        for name, file in write_report(path).items():
            print(f"{name}: {file}")
        return 0
    if (path / "progress.json").exists():
        try:
            from torchrl_mbrl.diagnostics.report import report_run
        except ImportError:
            print(f"{path} is a run directory; its per-run report "
                  "(torchrl_mbrl.diagnostics.report) is not available in this version.")
            return 2
        result = report_run(path)
        if result is not None:
            print(result)
        return 0
    p.error(f"{path} is neither a sweep directory (sweep.json) nor a run directory "
            "(progress.json)")
    return 2

