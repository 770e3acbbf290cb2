"""MBPO vs SAC on InvertedPendulum-v5 at 3,000 env steps.

Variants (same seeds, same env steps, same evaluation: 5 deterministic episodes every 500
steps on a separately seeded env). Default set:

- ``mbpo_paper``: MBPO with the MBPO paper's InvertedPendulum configuration - 10 SAC updates
  per env step, 500 random steps, rollout length 1, 100,000 branches every 250 steps (the
  pool holds the latest refit's), 95 % model data per minibatch, SAC target entropy -0.05 -
  except [64, 64] actor/critic nets and a 3 x 200 ensemble capped at 50 epochs per fit;
- ``sac_same_g_te``: SAC with the same ``gradient_steps=10``, ``learning_starts=500``,
  [64, 64] nets and target entropy -0.05 (the high update-to-data baseline);
- ``sac_default``: SB3 SAC defaults (1 update per step, ``learning_starts=100``).

With ``--variants``: ``mbpo`` / ``sac_same_g`` (the first recorded runs: 5,000 branches and
SB3's automatic target entropy), ``mbpo_te`` (``mbpo`` with target entropy -0.05), and
``mbpo_disagreement``, the off-by-default EXTENSION, not original MBPO: 5-step branches that
also stop where the ensemble's epistemic/aleatoric variance ratio exceeds 1.

Run:  python examples/benchmarks/mbpo_inverted_pendulum.py --seeds 0 1 2 --out runs/bench_ip
Writes ``results.json`` under ``--out`` and prints a markdown table.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from mbpo_common import machine, markdown_table, run_variants, stamp

G = "10"
# MBPO and its same-update baseline share smaller actor/critic nets ([64, 64], SB3's default is
# [256, 256]) so that 10 updates per env step fit a shared 2-core CPU; sac_default keeps
# every SB3 default.
NET = ["--net-arch", "64", "64"]
VARIANTS = {
    "mbpo": [
        "--algo", "mbpo", "--gradient-steps", G, "--learning-starts", "500",
        "--rollout-schedule", "1", "--rollout-batch-size", "5000", "--model-train-freq", "250",
        "--model-hidden", "200", "200", "200", "--model-max-epochs", "50", *NET,
    ],
    "sac_same_g": ["--algo", "sac", "--gradient-steps", G, "--learning-starts", "500", *NET],
    "sac_default": ["--algo", "sac"],
    # MBPO's published InvertedPendulum configuration sets SAC's target entropy to -0.05
    # (SB3's "auto" is -dim(A) = -1); the SAC baseline gets the same value.
    "mbpo_te": [
        "--algo", "mbpo", "--gradient-steps", G, "--learning-starts", "500",
        "--rollout-schedule", "1", "--rollout-batch-size", "5000", "--model-train-freq", "250",
        "--model-hidden", "200", "200", "200", "--model-max-epochs", "50", *NET,
        "--target-entropy", "-0.05",
    ],
    # ... and 100,000 one-step branches per refit with a 250-step epoch (the model pool
    # holds the latest refit's branches only), as in that configuration
    "mbpo_paper": [
        "--algo", "mbpo", "--gradient-steps", G, "--learning-starts", "500",
        "--rollout-schedule", "1", "--rollout-batch-size", "100000", "--model-train-freq", "250",
        "--epoch-length", "250", "--model-hidden", "200", "200", "200",
        "--model-max-epochs", "50", *NET, "--target-entropy", "-0.05",
    ],
    "sac_same_g_te": [
        "--algo", "sac", "--gradient-steps", G, "--learning-starts", "500", *NET,
        "--target-entropy", "-0.05",
    ],
    # EXTENSION, not original MBPO: 5-step branches cut where the ensemble disagrees
    "mbpo_disagreement": [
        "--algo", "mbpo", "--gradient-steps", G, "--learning-starts", "500",
        "--rollout-schedule", "5", "--rollout-batch-size", "5000", "--model-train-freq", "250",
        "--model-hidden", "200", "200", "200", "--model-max-epochs", "50",
        "--rollout-disagreement-threshold", "1.0", *NET,
    ],
}  # fmt: skip
DEFAULT_VARIANTS = ["mbpo_paper", "sac_same_g_te", "sac_default"]

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--variants", nargs="+", default=DEFAULT_VARIANTS, choices=list(VARIANTS))
    p.add_argument("--out", default="runs/bench_mbpo_inverted_pendulum")
    args = p.parse_args()
    print(f"{stamp()} on {machine()}")
    results = run_variants(
        "InvertedPendulum-v5",
        args.steps,
        args.seeds,
        {k: VARIANTS[k] for k in args.variants},
        Path(args.out),
        eval_freq=500,
    )
    print(markdown_table(results, args.steps, threshold=950))
