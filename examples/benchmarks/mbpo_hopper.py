"""MBPO vs SAC on Hopper-v5 (target: >= 2,000 by 50,000 env steps).

- ``mbpo``: the paper's Hopper configuration (20 SAC updates per step, rollout length
  scheduled 1 -> 15 over epochs 20 -> 100, 5,000 random steps first, 95 % model data per
  minibatch), except ``rollout_batch_size`` 20,000 (paper 100,000) and a 50-epoch cap per model
  fit, to fit a CPU;
- ``sac_same_g``: SAC with ``gradient_steps=20`` and ``learning_starts=5000``;
- ``sac_default``: SB3 SAC defaults.

Run:  python examples/benchmarks/mbpo_hopper.py --seeds 0 --steps 50000 --out runs/bench_hopper
On 2 shared CPU cores this takes far longer than 50k steps allow in an afternoon: the results
file records the partial curves that fitted.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mbpo_common import machine, markdown_table, run_variants, stamp

VARIANTS = {
    "mbpo": [
        "--algo", "mbpo", "--gradient-steps", "20", "--learning-starts", "5000",
        "--rollout-schedule", "20", "100", "1", "15", "--rollout-batch-size", "20000",
        "--model-train-freq", "250", "--model-max-epochs", "50",
    ],
    "sac_same_g": ["--algo", "sac", "--gradient-steps", "20", "--learning-starts", "5000"],
    "sac_default": ["--algo", "sac"],
}  # fmt: skip

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--steps", type=int, default=50_000)
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--eval-freq", type=int, default=1000)
    p.add_argument("--out", default="runs/bench_mbpo_hopper")
    args = p.parse_args()
    print(f"{stamp()} on {machine()}")
    results = run_variants(
        "Hopper-v5",
        args.steps,
        args.seeds,
        {k: VARIANTS[k] for k in args.variants},
        Path(args.out),
        eval_freq=args.eval_freq,
    )
    print(markdown_table(results, args.steps, threshold=2000))
