"""The ``mbrl`` console script: ``mbrl train {pets,mbpo,pilco} [options]``, ``mbrl sweep``
(Ray Tune sweeps, :mod:`torchrl_mbrl.sweep`) and ``mbrl report SWEEP_DIR | RUN_DIR``.

Each algorithm owns its options; this module only dispatches, through the one algorithm
registry (:mod:`torchrl_mbrl.registry`, which reaches ``sb3_mbrl`` by name).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from torchrl_mbrl import registry

__all__ = ["main"]


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``mbrl``; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="mbrl", description="Model-based RL runs: PETS, MBPO, PILCO."
    )
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="train an agent; `mbrl train ALGO --help` for options")
    commands = registry.train_commands()
    train.add_argument("algorithm", choices=sorted(commands))
    sub.add_parser("sweep", add_help=False,
                   help="seeds x envs x settings on Ray Tune; `mbrl sweep --help` for options")
    sub.add_parser("report", add_help=False,
                   help="report of a sweep directory (CIs over seeds) or of one run directory")
    if len(argv) >= 2 and argv[0] == "train" and argv[1] in commands:
        return commands[argv[1]].cli_main(argv[2:])
    if argv and argv[0] in ("sweep", "report"):
        sweep = importlib.import_module("torchrl_mbrl.sweep")
        cli = sweep.sweep_cli if argv[0] == "sweep" else sweep.report_cli
        return int(cli(argv[1:]) or 0)
    parser.parse_args(argv)  # prints usage / errors for anything else
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
