"""PETS on InvertedPendulum-v5 (reward 1 per step while |hinge angle| <= 0.2, up to 1000).

Random episodes last about 5 steps, so the agent first collects 100 random transitions
(``initial_steps``). The planning reward is the env's survival reward and the termination
function is known, so the planner avoids falling within its horizon; it does not see the
cart's rail limit until the model has data near it.

Usage::

    python examples/pets_inverted_pendulum.py --episodes 5 --seed 0 --out runs/pets_ip
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS, PRESETS

ENV_ID = "InvertedPendulum-v5"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=5, help="planned episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_ip")
    args = p.parse_args()
    settings = {k: v for k, v in PRESETS[ENV_ID].items() if k != "episodes"}
    agent = PETS(ENV_ID, seed=args.seed, out_dir=args.out, **settings)
    for r in agent.learn(args.episodes):
        kind = "random " if r["random"] else "planned"
        print(f"episode {r['episode']:2d} ({kind})  return {r['return']:7.1f}")


if __name__ == "__main__":
    main()
