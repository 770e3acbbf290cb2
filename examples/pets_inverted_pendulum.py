"""PETS on InvertedPendulum-v5 (reward 1 per step while |hinge angle| <= 0.2, up to 1000).

Random episodes last about 5 steps, so the preset first collects 100 random transitions
(``initial_steps``). The planning reward is the env's survival reward and the termination
function is known, so the planner avoids falling within its horizon; it does not see the
cart's rail limit until the model has data near it.

The script also shows resuming: it learns two planned episodes, then
``PETS.load(run_dir).learn()`` (as after a crash, in a new process) finishes the preset's
budget in the same run directory.

Usage::

    python examples/pets_inverted_pendulum.py --seed 0 --out runs/pets_ip
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_ip")
    args = p.parse_args()

    PETS("InvertedPendulum-v5", seed=args.seed, out_dir=args.out).learn(2)
    agent = PETS.load(args.out)  # e.g. after a crash: continues from agent.pt
    agent.learn()  # what is left of config.episodes
    for r in agent.history:
        kind = "random" if r["random"] else "planned"
        print(f"episode {r['episode']:2d}  {kind:7s}  return {r['return']:6.1f}")


if __name__ == "__main__":
    main()
