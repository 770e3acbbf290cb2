"""PILCO on the Pendulum-v1 swing-up (start hanging down, 4 s, torque bound 2).

``Pendulum-v1``'s own reset starts at a uniformly random angle; PILCO's setup for it
(:class:`torchrl_mbrl.pilco.PendulumSwingUp`) starts hanging down with small noise and holds
each action for two env steps (0.1 s), 40 control steps per trial. The policy is PILCO's RBF
network; the cost is the saturating cost of the pendulum tip's distance from upright. Returns
are the env's own rewards (about -700 for random actions over the 80 env steps).

Usage::

    OMP_NUM_THREADS=1 python examples/pilco_pendulum.py --trials 6 --seed 0 \
        --out runs/pilco_pendulum
"""

from __future__ import annotations

import argparse

import torch

from torchrl_mbrl.pilco import PILCO


def main() -> None:
    p = argparse.ArgumentParser(description="PILCO on the Pendulum-v1 swing-up")
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--opt-iters", type=int, default=30)
    p.add_argument("--num-basis", type=int, default=20)
    p.add_argument("--out", default="runs/pilco_pendulum")
    args = p.parse_args()
    torch.set_num_threads(1)
    agent = PILCO("Pendulum-v1", seed=args.seed, opt_iters=args.opt_iters,
                  num_basis=args.num_basis, out_dir=args.out)
    for r in agent.learn(args.trials):
        print(f"trial {r['trial']:2d}: return {r['return']:8.1f}  success {r['success']}  "
              f"realised cost {r['realised_cost']:5.2f}  predicted {r.get('predicted_cost')}")


if __name__ == "__main__":
    main()
