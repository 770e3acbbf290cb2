"""MBPO vs SAC on InvertedPendulum-v5 at 3,000 env steps.

Variants (same seeds, same env steps, same evaluation: 5 deterministic episodes at every
epoch's end, on a separately seeded env). Default set:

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
import runpy
from pathlib import Path

_COMMON = runpy.run_path(str(Path(__file__).with_name("mbpo_common.py")))  # from any folder

# Flags over the InvertedPendulum-v5 preset (MBPOConfig.presets: the paper's configuration with
# [64, 64] SAC nets, a 3 x 200 ensemble capped at 50 epochs, target entropy -0.05, 500 random
# steps, 10 updates per step), so `mbpo_paper` is the preset itself.
# SB3's "auto" target entropy, -dim(A) = -1.0 here (a "none" flag cannot undo a preset's value)
AUTO_ENTROPY = ["--target-entropy", "-1"]
VARIANTS = {
    "mbpo_paper": [],
    "sac_same_g_te": ["--algo", "sac"],
    "sac_default": [
        "--algo", "sac", "--gradient-steps", "1", "--learning-starts", "100",
        "--net-arch", "256", "256", *AUTO_ENTROPY,
    ],
    # the first recorded runs: 5,000 branches per refit, 1,000-step epochs
    "mbpo_te": ["--rollout-batch-size", "5000", "--epoch-length", "1000"],
    "mbpo": ["--rollout-batch-size", "5000", "--epoch-length", "1000", *AUTO_ENTROPY],
    "sac_same_g": ["--algo", "sac", *AUTO_ENTROPY],
    # EXTENSION, not original MBPO: 5-step branches cut where the ensemble disagrees
    "mbpo_disagreement": [
        "--rollout-schedule", "5", "--rollout-batch-size", "5000", "--epoch-length", "1000",
        "--rollout-disagreement-threshold", "1.0", *AUTO_ENTROPY,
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
    print(f"{_COMMON['stamp']()} on {_COMMON['machine']()}")
    results = _COMMON["run_variants"](
        "InvertedPendulum-v5",
        args.steps,
        args.seeds,
        {k: VARIANTS[k] for k in args.variants},
        Path(args.out),
    )
    print(_COMMON["markdown_table"](results, args.steps, threshold=950))
