"""PETS on Reacher-v5 (2-link arm, 50 steps; reward -distance - squared control).

The fingertip-to-target vector is part of the observation, so the known reward is a function
of the next observation and the action; the target stays fixed within an episode, which the
model learns as a zero increment. ``PETS("Reacher-v5")`` uses the ``Reacher-v5`` preset
(two random episodes, then 8 planned ones); constructor keywords override any field.

Usage::

    python examples/pets_reacher.py --seed 0 --out runs/pets_reacher
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--episodes", type=int, default=None, help="planned episodes (preset: 8)")
    p.add_argument("--out", default="runs/pets_reacher")
    args = p.parse_args()

    overrides = {} if args.episodes is None else {"episodes": args.episodes}
    agent = PETS("Reacher-v5", seed=args.seed, out_dir=args.out, **overrides).learn()
    for r in agent.history:
        print(f"episode {r['episode']:2d}  return {r['return']:7.2f}  random {r['random']}")
    print("summary:", agent.summary())


if __name__ == "__main__":
    main()
