"""PETS on Pendulum-v1 (200 steps, random start angle, torque bound 2).

The env's own reward ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` is the planning reward; a
random policy scores about -1200 per episode, a good swing-up controller about -150.

Usage::

    python examples/pets_pendulum.py --episodes 10 --seed 0 --out runs/pets_pendulum
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS, PRESETS

ENV_ID = "Pendulum-v1"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10, help="planned episodes (after 1 random)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_pendulum")
    args = p.parse_args()
    settings = {k: v for k, v in PRESETS[ENV_ID].items() if k != "episodes"}
    agent = PETS(ENV_ID, seed=args.seed, out_dir=args.out, **settings)
    for r in agent.learn(args.episodes):
        print(f"episode {r['episode']:2d}  return {r['return']:8.1f}")


if __name__ == "__main__":
    main()
