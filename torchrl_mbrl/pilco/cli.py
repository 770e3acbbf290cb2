"""``mbrl train pilco``: the PILCO command line (flags from :class:`PILCOConfig`)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from torchrl_mbrl.pilco.config import DEFAULT_ENV, PILCOConfig
from torchrl_mbrl.pilco.trainer import PILCO
from torchrl_mbrl.runs.run_dir import train_cli

__all__ = ["cli_main"]


def _report(agent: PILCO) -> None:
    print("trial  env_steps  return  success  predicted_cost  realised_cost")
    for r in agent.history:
        pred = r.get("predicted_cost")
        pred_s = "-" if pred is None else f"{pred:.2f}"
        print(f"{r['trial']:5d}  {r['env_steps']:9d}  {r['return']:6.2f}  "
              f"{r.get('success')!s:7}  {pred_s:>14}  {r['realised_cost']:13.2f}")


def cli_main(argv: Sequence[str] | None = None) -> int:
    """``mbrl train pilco``: parse ``argv``, train (or resume), print the rows; exit code 0.

    Flags: ``--env --seed --out --device --threads --resume`` plus one per
    :class:`PILCOConfig` field (``--trials``, ``--opt-iters``, ``--stop-on-success``, ...);
    the env id's preset is the starting point. Default ``--out``:
    ``runs/pilco/<env>-s<seed>``.

    Examples:
        >>> cli_main(["--env", "Pendulum-v1", "--trials", "3", "--out", "runs/p",
        ...           "--no-progress"])  # doctest: +SKIP
        trial  env_steps  return  success  predicted_cost  realised_cost
            0         40  ...
        run directory: runs/p
        0
        >>> cli_main(["--resume", "runs/p", "--trials", "5"])  # two more trials  # doctest: +SKIP
        0
    """

    def build(args: argparse.Namespace, config: PILCOConfig, out: Path) -> PILCO:
        if config.trials < 1:
            raise SystemExit("--trials must be >= 1")
        return PILCO.from_config(args.env, config, seed=args.seed, device=args.device or "cpu",
                                 out_dir=out)

    def resume(args: argparse.Namespace, run_dir: Path) -> PILCO:
        # train_cli allows only the budget and --progress/--no-progress with --resume
        extra = {} if getattr(args, "progress", None) is None else {"progress": args.progress}
        return PILCO.load(run_dir, device=args.device, **extra)

    return train_cli(
        argv, prog="mbrl train pilco",
        description="PILCO: GP dynamics, analytic moment matching, gradient policy search.",
        config_cls=PILCOConfig, default_env=DEFAULT_ENV, budget_field="trials",
        build=build, resume=resume, report=_report,
    )
