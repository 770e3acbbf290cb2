"""PETS on Gymnasium-Robotics ``FetchReachDense-v4`` (50 steps, reward -||gripper - goal||).

``make_env`` flattens the goal dict to ``[observation (10), achieved_goal (3),
desired_goal (3)]``; the Task's reward reads the two goal slices of the next observation.
``success`` is the env's ``info["is_success"]`` (within 5 cm) at the last step.
``PETS("FetchReachDense-v4")`` uses that env's preset (two random episodes, then 5 planned).

Usage::

    python examples/pets_fetch_reach.py --seed 0 --out runs/pets_fetch_reach
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_fetch_reach")
    args = p.parse_args()

    agent = PETS("FetchReachDense-v4", seed=args.seed, out_dir=args.out).learn()
    for r in agent.history:
        print(f"episode {r['episode']:2d}  return {r['return']:7.2f}  success {r['success']}")
    rate = sum(bool(r["success"]) for r in agent.history if not r["random"])
    print(f"planned episodes ending in success: {rate} of {agent.budget_done}")


if __name__ == "__main__":
    main()
