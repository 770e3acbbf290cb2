"""MBPO on Hopper-v5 with the MBPO authors' Hopper configuration (the ``Hopper-v5`` preset).

Run:  python examples/mbpo_hopper.py [ENV_STEPS]      (hours on a CPU)
The preset is the authors' Hopper config - rollout schedule ``(20, 150, 1, 15)`` (length 1
until epoch 20, rising to 15 by epoch 150), 20 SAC updates per step, 100,000 branches per
refit every 250 steps, 5,000 random steps, model fits to early stopping (the holdout checked
every 20 minibatches). The policy sees Hopper's standard 11-dim observation, as SAC's does.
The run directory is checkpointed every epoch: after a crash,
``MBPO.load("runs/mbpo_hopper").learn()`` (or ``mbrl train mbpo --resume runs/mbpo_hopper``)
continues it.
"""

from __future__ import annotations

import sys

from sb3_mbrl import MBPO

if __name__ == "__main__":
    steps = int(sys.argv[1]) if len(sys.argv) > 1 else None  # default: config.steps (125k)
    agent = MBPO("MlpPolicy", "Hopper-v5", seed=0, out_dir="runs/mbpo_hopper", verbose=1)
    assert agent.config.rollout_schedule == (20, 150, 1, 15)
    # Hopper's termination (unhealthy state) comes from its registered Task.
    agent.learn(steps, progress_bar=True)
    last = agent.history[-1]
    print(f"{last['env_steps']} env steps: evaluation return {last['return']:.1f}")
