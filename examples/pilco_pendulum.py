"""PILCO on the Pendulum-v1 swing-up (start hanging down, 4 s, torque bound 2).

``Pendulum-v1``'s own reset starts at a uniformly random angle; PILCO's setup for it
(:class:`torchrl_mbrl.pilco.PendulumSwingUp`) starts hanging down with small noise and holds
each action for two env steps (0.1 s), 40 control steps per trial. ``PILCO("Pendulum-v1")``
uses the id's preset (30 L-BFGS iterations per trial); keyword arguments override single
config fields. Returns are the env's own rewards (about -700 for random actions).

This script trains without a run directory, then saves the agent to a file and shows that
the loaded agent acts the same.

Usage (a few minutes on one core)::

    python examples/pilco_pendulum.py
"""

from __future__ import annotations

import numpy as np
import torch

from torchrl_mbrl.pilco import PILCO

torch.set_num_threads(1)
agent = PILCO("Pendulum-v1", seed=0, num_basis=20, trials=6).learn()
for r in agent.history:
    print(f"trial {r['trial']:2d}: return {r['return']:8.1f}  success {r.get('success')}  "
          f"realised cost {r['realised_cost']:5.2f}  predicted {r.get('predicted_cost')}")

path = agent.save("pilco_pendulum.pt")  # GP data and hyperparameters, controller, rows, RNGs
loaded = PILCO.load(path)
obs, _ = agent.env.reset(seed=1)
assert np.array_equal(loaded.act(obs), agent.act(obs))
print(f"saved to {path}; config {loaded.config.to_dict()}")
