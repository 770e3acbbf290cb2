"""``mbrl train pilco``: run PILCO on an env and write a run directory."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

__all__ = ["build_parser", "cli_main"]


def build_parser() -> argparse.ArgumentParser:
    """The options of ``mbrl train pilco``."""
    p = argparse.ArgumentParser(
        prog="mbrl train pilco",
        description="PILCO: GP dynamics, analytic moment matching, gradient policy search.",
    )
    p.add_argument("--env", default="mbrl/CartPoleSwingUp-v0",
                   help="env id with a PILCO setup (mbrl/CartPoleSwingUp-v0, Pendulum-v1)")
    p.add_argument("--trials", type=int, default=10, help="policy-search trials (default 10)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="run directory (CSV/JSON, PNG, pilco.pt)")
    p.add_argument("--controller", choices=("rbf", "linear"), default="rbf")
    p.add_argument("--num-basis", type=int, default=50, help="RBF basis functions")
    p.add_argument("--squash", choices=("sin3", "sin", "none"), default="sin3")
    p.add_argument("--horizon", type=int, default=None, help="default: the episode length")
    p.add_argument("--random-rollouts", type=int, default=1)
    p.add_argument("--optimizer", choices=("lbfgs", "adam"), default="lbfgs")
    p.add_argument("--opt-iters", type=int, default=100)
    p.add_argument("--opt-restarts", type=int, default=0)
    p.add_argument("--max-inducing", type=int, default=300,
                   help="the GP goes sparse (FITC) above this many points")
    p.add_argument("--device", default="cpu")
    p.add_argument("--stop-on-success", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    return p


def cli_main(argv: Sequence[str] | None = None) -> int:
    """Parse ``argv`` (without ``mbrl train pilco``), train, print a summary; exit code 0.

    Examples:
        >>> cli_main(["--env", "Pendulum-v1", "--trials", "1", "--opt-iters", "1",
        ...           "--num-basis", "5", "--no-progress"])  # doctest: +ELLIPSIS
        trial ...
        0
    """
    args = build_parser().parse_args(list(argv) if argv is not None else None)
    if args.trials < 1:
        raise SystemExit("--trials must be >= 1")
    from torchrl_mbrl.pilco.trainer import PILCO

    agent = PILCO(
        args.env, seed=args.seed, controller=args.controller, num_basis=args.num_basis,
        squash=args.squash, horizon=args.horizon, num_random_rollouts=args.random_rollouts,
        optimizer=args.optimizer, opt_iters=args.opt_iters, opt_restarts=args.opt_restarts,
        max_inducing=args.max_inducing, device=args.device, out_dir=args.out,
        progress=not args.no_progress,
    )
    rows = agent.learn(args.trials, stop_on_success=args.stop_on_success)
    print("trial  env_steps  return  success  predicted_cost  realised_cost")
    for r in rows:
        pred = r.get("predicted_cost")
        pred_s = "-" if pred is None else f"{pred:.2f}"
        print(f"{r['trial']:5d}  {r['env_steps']:9d}  {r['return']:6.2f}  {r['success']!s:7}  "
              f"{pred_s:>14}  {r['realised_cost']:13.2f}")
    if args.out is not None:
        print(f"run directory: {args.out}")
    return 0
