"""PETS on Gymnasium-Robotics ``FetchReachDense-v4`` (50 steps, reward -||gripper - goal||).

``make_env`` flattens the goal dict to ``[observation (10), achieved_goal (3),
desired_goal (3)]``; the Task's reward reads the two goal slices of the next observation.
``success`` is the env's ``info["is_success"]`` (within 5 cm) at the last step.

Usage::

    python examples/pets_fetch_reach.py --episodes 5 --seed 0 --out runs/pets_fetch_reach
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=5, help="planned episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_fetch_reach")
    args = p.parse_args()
    agent = PETS(
        "FetchReachDense-v4", seed=args.seed, out_dir=args.out, num_members=5, num_elites=5,
        hidden_sizes=(200, 200), planning_horizon=10, optim_steps=3, num_candidates=100,
        top_k=10, num_particles=4, initial_episodes=2,
    )
    for r in agent.learn(args.episodes):
        print(f"episode {r['episode']:2d}  return {r['return']:7.2f}  success {r['success']}")


if __name__ == "__main__":
    main()
