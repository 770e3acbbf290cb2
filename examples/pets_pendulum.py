"""PETS on Pendulum-v1 (200 steps, random start angle, torque bound 2), built from a config.

The env's own reward ``-(theta^2 + 0.1 theta_dot^2 + 0.001 u^2)`` is the planning reward; a
random policy scores about -1200 per episode, a good swing-up controller about -150. This
script starts from the preset config, changes one planner setting with ``replace`` and saves
the agent to a file.

Usage::

    python examples/pets_pendulum.py --seed 0 --horizon 25
"""

from __future__ import annotations

import argparse
import statistics

from torchrl_mbrl.pets import PETS, PETSConfig


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=25, help="planning horizon (preset: 25)")
    p.add_argument("--save", default="runs/pets_pendulum.pt")
    args = p.parse_args()

    config = PETSConfig.preset("Pendulum-v1").replace(planning_horizon=args.horizon)
    agent = PETS("Pendulum-v1", config, seed=args.seed).learn()
    returns = [r["return"] for r in agent.history]
    print("returns:", ", ".join(f"{x:.1f}" for x in returns))
    print(f"mean return over episodes 6-10: {statistics.mean(returns[6:11]):.1f}")

    path = agent.save(args.save)
    loaded = PETS.load(path)
    assert loaded.config == agent.config and loaded.history == agent.history
    print(f"saved to {path}; loaded config horizon {loaded.config.planner.planning_horizon}")


if __name__ == "__main__":
    main()
