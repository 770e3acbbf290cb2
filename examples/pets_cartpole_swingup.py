"""PETS on the PILCO cart-pole swing-up (``mbrl/CartPoleSwingUp-v0``, 40 steps of 0.1 s).

The README's main job from Python: ``PETS(env_id)`` starts from the env's preset
(``PETSConfig.preset(env_id)``: one random episode, then 10 planned ones with an ensemble of
5 probabilistic networks and CEM over 15-step action sequences with 5 TS-inf particles per
candidate), the same agent ``mbrl train pets`` builds. ``success`` means the pole tip stayed
within 0.1 m of upright for the last 10 steps.

Usage::

    python examples/pets_cartpole_swingup.py --seed 0 --out runs/pets_swingup
"""

from __future__ import annotations

import argparse

from torchrl_mbrl.pets import PETS


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/pets_swingup")
    args = p.parse_args()

    agent = PETS("mbrl/CartPoleSwingUp-v0", seed=args.seed, out_dir=args.out)
    print(agent.config.planner)  # the preset's planner settings
    agent.learn()  # config.episodes planned episodes; checkpoints agent.pt after each
    for r in agent.history:
        print(f"episode {r['episode']:2d}  return {r['return']:6.2f}  success {r['success']}")
    hits = [r["episode"] for r in agent.history if r["success"]]
    print("first success:", hits[0] if hits else None)

    # The run directory holds the agent: load it back and act with the learned model.
    loaded = PETS.load(args.out, progress=False)
    obs = loaded.dataset()[0][0].numpy()
    print("action at the first observed state:", loaded.predict(obs))


if __name__ == "__main__":
    main()
