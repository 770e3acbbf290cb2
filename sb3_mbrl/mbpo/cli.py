"""``mbrl train mbpo``: MBPO (or its SAC baseline) trained into a run directory."""

from __future__ import annotations

import argparse
import json
import pathlib
from collections.abc import Sequence

from sb3_mbrl.mbpo.config import MBPOConfig
from sb3_mbrl.mbpo.mbpo import MBPO
from torchrl_mbrl.runs.run_dir import train_cli

__all__ = ["cli_main"]


def _cli_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--algo", choices=("mbpo", "sac"), default=None,
        help="sac: the SAC baseline (no model; real data only) with the same config, rows and "
        "run directory (default mbpo)",
    )  # fmt: skip
    parser.add_argument("--verbose", type=int, default=0, help="SB3's verbosity (stdout logs)")


def _sb3_logs(agent: MBPO, run_dir: pathlib.Path, verbose: int) -> MBPO:
    from stable_baselines3.common.logger import configure

    agent.verbose = verbose
    agent.set_logger(configure(str(run_dir / "sb3"), ["stdout", "csv"] if verbose else ["csv"]))
    return agent


def _cli_build(args: argparse.Namespace, config: MBPOConfig, out: pathlib.Path) -> MBPO:
    if config.steps_below_one_epoch:  # no evaluation row, curve or summary return
        raise SystemExit(
            f"mbrl train mbpo: --steps {config.steps} is less than one epoch (--epoch-length "
            f"{config.epoch_length}), so the run would log no evaluation row; pass "
            f"--epoch-length {config.steps} (or fewer) or more --steps."
        )
    if args.algo == "sac":
        config = config.replace(model_based=False)
    agent = MBPO.from_config(
        args.env, config, seed=args.seed, device=args.device or "cpu", out_dir=out
    )
    return _sb3_logs(agent, out, args.verbose)


def _cli_resume(args: argparse.Namespace, run_dir: pathlib.Path) -> MBPO:
    if args.algo is not None:
        raise SystemExit("mbrl train mbpo: --resume continues the saved run; drop --algo.")
    agent = MBPO.load(run_dir, device=args.device or "cpu")
    if getattr(args, "progress", None) is not None:
        agent.config = agent.config.replace(progress=args.progress)
    return _sb3_logs(agent, run_dir, args.verbose)


def _cli_report(agent: MBPO) -> None:
    print(json.dumps(agent.summary()))


def cli_main(argv: Sequence[str] | None = None) -> int:
    """
    ``mbrl train mbpo``: train MBPO (or ``--algo sac``, the SAC baseline) into a run directory.

    The flags are :class:`MBPOConfig`'s fields (``mbrl train mbpo --help``) plus the shared
    ``--env --seed --out --device --threads --resume``; ``--env ID`` starts from the env's
    preset, as ``MBPO(policy, "ID")`` does. The run directory (default
    ``runs/mbpo/<env>-s<seed>``) holds ``config.json``, ``progress.csv``/``progress.json``
    (one row per epoch), ``learning_curve.png``, ``summary.json``, the checkpoint
    ``agent.zip`` and SB3's own logs under ``sb3/``; ``--resume RUN_DIR`` continues it.

    :param argv: The arguments after ``mbrl train mbpo``
    :return: The exit code
    """
    return train_cli(
        argv,
        prog="mbrl train mbpo",
        description="Train MBPO (a stable-baselines3 SAC subclass) into a run directory.",
        config_cls=MBPOConfig,
        default_env="InvertedPendulum-v5",
        budget_field="steps",
        build=_cli_build,
        resume=_cli_resume,
        learn=lambda agent, n: agent.learn(n, progress_bar=agent.config.progress),
        extra_arguments=_cli_arguments,
        report=_cli_report,
    )
