"""PETS on the PILCO cart-pole swing-up (``mbrl/CartPoleSwingUp-v0``, 40 steps of 0.1 s).

The same run as ``mbrl train pets`` (the README's main job): one random episode, then an
ensemble of 5 probabilistic networks, CEM over 15-step action sequences with 5 TS-inf
particles per candidate, retrained after every episode. ``success`` means the pole tip stayed
within 0.1 m of upright for the last 10 steps.

Usage::

    python examples/pets_cartpole_swingup.py --episodes 10 --seed 0 --out runs/pets_swingup
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS, PRESETS

ENV_ID = "mbrl/CartPoleSwingUp-v0"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=10, help="planned episodes (after 1 random)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_swingup")
    args = p.parse_args()
    settings = {k: v for k, v in PRESETS[ENV_ID].items() if k != "episodes"}
    agent = PETS(ENV_ID, seed=args.seed, out_dir=args.out, **settings)
    for r in agent.learn(args.episodes):
        print(f"episode {r['episode']:2d}  return {r['return']:6.2f}  success {r['success']}")
    agent.save(f"{args.out}/model.pt")


if __name__ == "__main__":
    main()
