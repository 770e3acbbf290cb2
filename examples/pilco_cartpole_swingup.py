"""PILCO on the cart-pole swing-up (``mbrl/CartPoleSwingUp-v0``), as in Deisenroth & Rasmussen 2011.

The Python API in four steps: build the agent from the env id's preset
(``PILCOConfig.preset("mbrl/CartPoleSwingUp-v0")``: 50 RBF basis functions squashed by PILCO's
sin^3 to +-10 N, 50 L-BFGS iterations per trial on the analytic expected cost over 40 steps),
``learn`` until the first success, read ``history``, and load the run directory back.
``mbrl train pilco --stop-on-success`` builds the same agent from the command line.

Usage (about 10 minutes on one core)::

    python examples/pilco_cartpole_swingup.py
"""

from __future__ import annotations

import torch

from torchrl_mbrl.pilco import PILCO, PILCOConfig

torch.set_num_threads(1)  # the moment-matching ops are small: threads only add overhead
config = PILCOConfig.preset("mbrl/CartPoleSwingUp-v0").replace(trials=10, stop_on_success=True)
agent = PILCO("mbrl/CartPoleSwingUp-v0", config, seed=0, out_dir="runs/pilco_cartpole")
agent.learn()  # trial 0 (a random rollout), then up to config.trials PILCO trials

for r in agent.history:
    print(f"trial {r['trial']:2d}: return {r['return']:6.2f}  success {r.get('success')}  "
          f"realised cost {r['realised_cost']:5.2f}  predicted {r.get('predicted_cost')}")
first = next((r["trial"] for r in agent.history[1:] if r.get("success")), None)
print(f"first success: trial {first}" if first else "no success within the trial budget")

# The run directory holds config.json, progress.csv/.json, learning_curve.png, summary.json
# and agent.pt; loading it continues the same run (here: it is finished, learn adds nothing).
again = PILCO.load("runs/pilco_cartpole")
assert again.history == agent.history and again.trial == agent.trial
