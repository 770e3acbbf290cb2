"""Shared driver of the MBPO benchmarks: MBPO vs SAC (defaults) vs SAC (MBPO's gradient_steps).

Each run goes through ``mbrl train mbpo`` (:func:`sb3_mbrl.mbpo.cli_main`), so a benchmark run
directory is exactly a CLI run directory (``progress.csv``, ``learning_curve.png``, SB3 logs),
with one row per MBPO epoch. The benchmark scripts load this file by its path
(``runpy.run_path``), so they run from any folder.
"""

from __future__ import annotations

import json
import platform
import subprocess
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sb3_mbrl.mbpo import cli_main


def run_variants(
    env_id: str,
    steps: int,
    seeds: Sequence[int],
    variants: dict[str, list[str]],
    out_root: Path,
    eval_episodes: int = 5,
) -> list[dict[str, Any]]:
    """Run every variant (extra ``mbrl train mbpo`` flags over the env's preset) for every
    seed (seed-major order, so partial results stay paired)."""
    results = []
    for seed in seeds:
        for name, extra in variants.items():
            out = out_root / name / f"seed{seed}"
            argv = [
                "--env", env_id, "--steps", str(steps), "--seed", str(seed), "--out", str(out),
                "--eval-episodes", str(eval_episodes), "--no-progress", *extra,
            ]  # fmt: skip
            print(f"== {name} seed {seed}: mbrl train mbpo {' '.join(argv)}", flush=True)
            cli_main(argv)
            summary = json.loads((out / "summary.json").read_text())
            rows = json.loads((out / "progress.json").read_text())
            results.append({"variant": name, "seed": seed, **summary, "rows": rows})
            (out_root / "results.json").write_text(json.dumps(results, indent=2))
    return results


def first_step_at(rows: list[dict[str, Any]], threshold: float) -> int | None:
    """First evaluated env step whose mean return is >= threshold."""
    for r in rows:
        if r["return"] >= threshold:
            return int(r["env_steps"])
    return None


def return_at(rows: list[dict[str, Any]], env_steps: int) -> float | None:
    """Mean evaluation return of the last row at or before ``env_steps``."""
    sel = [r for r in rows if r["env_steps"] <= env_steps]
    return sel[-1]["return"] if sel else None


def markdown_table(
    results: list[dict[str, Any]], at_steps: int, threshold: float | None = None
) -> str:
    """Per-run table: return at ``at_steps``, best, first step >= threshold, time/1k steps."""
    head = "| variant | seed | env steps | return @ {s} | best return | {t}wall s / 1k steps |"
    head = head.format(s=at_steps, t=f"first step >= {threshold:g} | " if threshold else "")
    cols = head.count("|") - 1
    lines = [head, "|" + "---|" * cols]
    for r in results:
        steps = r["env_steps"] or 0
        per_k = 1000.0 * (r["wall_time_s"] or 0.0) / max(steps, 1)
        ret, best = return_at(r["rows"], at_steps), r["best_return"]
        cells = [
            r["variant"], str(r["seed"]), str(steps),
            "n/a" if ret is None else f"{ret:.1f}", "n/a" if best is None else f"{best:.1f}",
        ]  # fmt: skip
        if threshold is not None:
            cells.append(str(first_step_at(r["rows"], threshold) or "not reached"))
        cells.append(f"{per_k:.1f}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def machine() -> str:
    """One line describing this machine."""
    try:
        cpu = subprocess.run(
            ["sh", "-c", "grep -m1 'model name' /proc/cpuinfo | cut -d: -f2"],
            capture_output=True, text=True, check=False,
        ).stdout.strip()  # fmt: skip
    except OSError:
        cpu = platform.processor()
    import os

    return f"{cpu or platform.processor()}, {os.cpu_count()} logical cores, {platform.platform()}"


def stamp() -> str:
    return time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
