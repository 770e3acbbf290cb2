"""PILCO on the cart-pole swing-up (``mbrl/CartPoleSwingUp-v0``), as in Deisenroth & Rasmussen 2011.

One random rollout, then per trial: fit the GP on the state increments, optimise the RBF
policy (50 basis functions, PILCO's sin^3 squashing to +-10 N) by L-BFGS on the analytic
expected saturating cost of the pole-tip distance over 40 steps (4 s), run it once.

Usage::

    OMP_NUM_THREADS=1 python examples/pilco_cartpole_swingup.py --trials 10 --seed 0 \
        --out runs/pilco_cartpole

(equivalently: ``mbrl train pilco --env mbrl/CartPoleSwingUp-v0 --trials 10 --seed 0 --out ...``).
The run directory gets ``progress.csv``/``.json`` (one row per trial), ``learning_curve.png``
(return, with predicted and realised cost) and ``pilco.pt`` (GP data, hyperparameters and
controller; ``PILCO.load(path)`` restores it).
"""

from __future__ import annotations

import argparse

import torch

from torchrl_mbrl.pilco import PILCO


def main() -> None:
    p = argparse.ArgumentParser(description="PILCO on mbrl/CartPoleSwingUp-v0")
    p.add_argument("--trials", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--opt-iters", type=int, default=50)
    p.add_argument("--out", default="runs/pilco_cartpole")
    args = p.parse_args()
    torch.set_num_threads(1)  # the moment-matching ops are small: threads only add overhead
    agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=args.seed, opt_iters=args.opt_iters,
                  out_dir=args.out)
    rows = agent.learn(args.trials, stop_on_success=True)
    for r in rows:
        print(f"trial {r['trial']:2d}: return {r['return']:6.2f}  success {r['success']}  "
              f"realised cost {r['realised_cost']:5.2f}  predicted {r.get('predicted_cost')}")
    first = next((r["trial"] for r in rows if r["success"]), None)
    print(f"first success: trial {first}" if first else "no success within the trial budget")


if __name__ == "__main__":
    main()
