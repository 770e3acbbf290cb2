"""PETS on Reacher-v5 (2-link arm, 50 steps; reward -distance - squared control).

The fingertip-to-target vector is part of the observation, so the known reward is a function
of the next observation and the action; the target stays fixed within an episode, which the
model learns as a zero increment.

Usage::

    python examples/pets_reacher.py --episodes 8 --seed 0 --out runs/pets_reacher
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=8, help="planned episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_reacher")
    args = p.parse_args()
    agent = PETS(
        "Reacher-v5", seed=args.seed, out_dir=args.out, num_members=5, num_elites=5,
        hidden_sizes=(200, 200), planning_horizon=10, optim_steps=4, num_candidates=150,
        top_k=15, num_particles=5, initial_episodes=2,
    )
    for r in agent.learn(args.episodes):
        print(f"episode {r['episode']:2d}  return {r['return']:7.2f}  random {r['random']}")


if __name__ == "__main__":
    main()
