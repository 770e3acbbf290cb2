"""Benchmark: PILCO trials to the first success on the cart-pole swing-up (or Pendulum-v1).

For each seed, runs ``PILCO(env, seed=s, stop_on_success=True).learn(trials)`` (the env id's
preset, :class:`~torchrl_mbrl.pilco.PILCOConfig`, with the flags given) and records the
trial of the first success (``info["is_success"]`` for the cart-pole: pole tip within 0.1 m of
upright over the last 1 s of the 4 s episode), the interaction time up to it, the returns and
predicted vs realised costs, and the wall time. Writes one run directory per seed under
``--out`` and prints a Markdown table (paste it into ``results/pilco_swingup.md``).

Target (issue 6, after the PILCO paper's ~7 trials and < 20 s of interaction): success within
<= 10 trials in 3 of 3 seeds on ``mbrl/CartPoleSwingUp-v0``.

Usage::

    OMP_NUM_THREADS=1 python examples/benchmarks/pilco_swingup.py --seeds 0 1 2 --trials 10
    OMP_NUM_THREADS=1 python examples/benchmarks/pilco_swingup.py --env Pendulum-v1 --seeds 0

It imports only the installed package, so it runs from any folder.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

from torchrl_mbrl.pilco import PILCO


def run_seed(args: argparse.Namespace, seed: int) -> dict:
    start = time.perf_counter()
    overrides = {k: getattr(args, k) for k in ("opt_iters", "num_basis", "max_inducing")
                 if getattr(args, k) is not None}
    agent = PILCO(
        args.env, seed=seed, out_dir=Path(args.out) / f"{args.env.replace('/', '_')}_seed{seed}",
        trials=args.trials, stop_on_success=True, progress=not args.no_progress, **overrides,
    )
    rows = agent.learn().history
    first = next((r["trial"] for r in rows[1:] if r.get("success")), None)
    dt = agent.setup.episode_steps * (0.1)  # both setups use 0.1 s control steps
    return {
        "seed": seed,
        "first_success_trial": first,
        # interaction up to and including the successful trial (random rollout included)
        "interaction_s": None if first is None else (
            first + agent.config.num_random_rollouts) * dt,
        "config": agent.config.to_dict(),
        "returns": [round(r["return"], 3) for r in rows],
        "predicted_cost": [
            None if r.get("predicted_cost") is None else round(r["predicted_cost"], 2)
            for r in rows
        ],
        "realised_cost": [round(r["realised_cost"], 2) for r in rows],
        "wall_s": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mbrl/CartPoleSwingUp-v0")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--opt-iters", type=int, default=None, help="default: the env's preset")
    p.add_argument("--num-basis", type=int, default=None, help="default: the env's preset")
    p.add_argument("--max-inducing", type=int, default=None, help="default: the env's preset")
    p.add_argument("--out", default="runs/pilco_swingup")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args()
    torch.set_num_threads(1)
    results = []
    for seed in args.seeds:
        results.append(run_seed(args, seed))
        print(json.dumps(results[-1]), flush=True)
    meta = {
        "command": "python examples/benchmarks/pilco_swingup.py " + " ".join(
            f"--{k.replace('_', '-')} {' '.join(map(str, v)) if isinstance(v, list) else v}"
            for k, v in vars(args).items() if k != "no_progress" and v is not None),
        "date_utc": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
        "machine": f"{platform.machine()} {platform.processor() or ''} "
                   f"torch {torch.__version__}, {torch.get_num_threads()} thread(s)",
    }
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "summary.json").write_text(json.dumps({**meta, "results": results},
                                                            indent=2))
    ok = sum(r["first_success_trial"] is not None for r in results)
    print(f"\n{meta['command']}\n{meta['date_utc']} UTC, {meta['machine']}\n")
    print("| seed | first success (trial) | interaction to success (s) | wall time (s) |")
    print("|---|---|---|---|")
    for r in results:
        print(f"| {r['seed']} | {r['first_success_trial'] or 'none in budget'} | "
              f"{r['interaction_s'] or '-'} | {r['wall_s']} |")
    print(f"\nsuccess within {args.trials} trials: {ok} of {len(results)} seeds")


if __name__ == "__main__":
    main()
