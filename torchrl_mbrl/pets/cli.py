"""``mbrl train pets``: run PETS from the command line and write a run directory."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from torchrl_mbrl.pets.config import DEFAULT_ENV, PETSConfig
from torchrl_mbrl.pets.loop import PETS
from torchrl_mbrl.runs.run_dir import train_cli

__all__ = ["cli_main"]


def _print_summary(agent: PETS) -> None:
    for r in agent.history:
        extra = f" success={r['success']}" if "success" in r else ""
        nll = r.get("holdout_nll")
        nll_s = f" holdout_nll={nll:.3f}" if isinstance(nll, float) and math.isfinite(nll) else ""
        plan = f" plan={r['plan_ms']:.0f}ms/step" if "plan_ms" in r else " (random)"
        print(f"episode {r['episode']:3d}  return {r['return']:9.2f}  steps {r['env_steps']:6d}"
              f"{plan}{extra}{nll_s}")


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``mbrl train pets [options]``: run PETS and write a run directory. Returns 0.

    The flags are :class:`PETSConfig`'s fields; the settings start from
    ``PETSConfig.for_env(--env)``, as ``PETS(env_id)`` does. ``--resume RUN_DIR`` continues a
    run from its last checkpoint.
    """

    def build(args: Any, config: PETSConfig, out: Path) -> PETS:
        return PETS.from_config(args.env, config, seed=args.seed, device=args.device or "cpu",
                                out_dir=out)

    def resume(args: Any, run_dir: Path) -> PETS:
        given = {k: getattr(args, k) for k in ("episodes", "progress")
                 if getattr(args, k, None) is not None}
        return PETS.load(run_dir, device=args.device, **given)

    return train_cli(
        argv,
        prog="mbrl train pets",
        description=(
            "Train PETS (probabilistic ensemble + trajectory sampling + CEM/MPC). Without "
            f"options: {DEFAULT_ENV} at its preset (learns in a few minutes on 2 CPU cores); "
            "an env without a preset gets the PETS paper's setting. Writes config.json, "
            "progress.csv/.json, learning_curve.png, summary.json and agent.pt to --out."
        ),
        config_cls=PETSConfig,
        default_env=DEFAULT_ENV,
        budget_field="episodes",
        build=build,
        resume=resume,
        report=_print_summary,
    )
