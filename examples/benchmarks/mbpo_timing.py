"""Wall-clock per 1,000 env steps: MBPO vs SAC with the same ``gradient_steps`` (target <= 1.5x).

Both agents first collect ``learning_starts`` random steps; then they alternate chunks of
``model_train_freq`` env steps (MBPO refits its model and regenerates its branches once per
chunk, so each MBPO chunk carries its full model cost), so that load changes on a shared
machine hit both alike. Same env, seed, nets, batch size and updates per step.

Run:  python examples/benchmarks/mbpo_timing.py --env InvertedPendulum-v5 --chunks 4
"""

from __future__ import annotations

import argparse
import json
import runpy
import time
from pathlib import Path

from stable_baselines3 import SAC

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

_COMMON = runpy.run_path(str(Path(__file__).with_name("mbpo_common.py")))  # from any folder

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--env", default="InvertedPendulum-v5")
    p.add_argument("--gradient-steps", type=int, default=10)
    p.add_argument("--learning-starts", type=int, default=500)
    p.add_argument("--chunk", type=int, default=250)
    p.add_argument("--chunks", type=int, default=4)
    p.add_argument("--rollout-batch-size", type=int, default=5000)
    p.add_argument("--rollout-length", type=int, default=1)
    p.add_argument("--net-arch", type=int, nargs="+", default=[64, 64])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    print(f"{_COMMON['stamp']()} on {_COMMON['machine']()}")
    common = dict(
        gradient_steps=args.gradient_steps,
        learning_starts=args.learning_starts,
        policy_kwargs=dict(net_arch=list(args.net_arch)),
        seed=args.seed,
    )
    agents = {
        "mbpo": MBPO(
            "MlpPolicy",
            make_env(args.env, seed=args.seed),
            rollout_schedule=args.rollout_length,
            rollout_batch_size=args.rollout_batch_size,
            model_train_freq=args.chunk,
            hidden_sizes=(200, 200, 200),
            max_epochs=50,
            small_data_scaling=False,  # time the configured sizes, as recorded
            eval_episodes=0,  # no per-epoch evaluation inside the timed chunks
            **common,
        ),
        "sac": SAC("MlpPolicy", make_env(args.env, seed=args.seed), **common),
    }
    for agent in agents.values():
        agent.learn(args.learning_starts)
    seconds = dict.fromkeys(agents, 0.0)
    for i in range(args.chunks):
        for name, agent in agents.items():
            start = time.perf_counter()
            agent.learn(args.chunk, reset_num_timesteps=False)
            seconds[name] += time.perf_counter() - start
        print(f"chunk {i + 1}: " + ", ".join(f"{k} {v:.1f}s" for k, v in seconds.items()))
    steps = args.chunk * args.chunks
    per_k = {k: 1000.0 * v / steps for k, v in seconds.items()}
    result = {
        "env": args.env,
        "env_steps_timed": steps,
        "seconds_per_1000_steps": per_k,
        "ratio_mbpo_over_sac": per_k["mbpo"] / per_k["sac"],
        "args": vars(args),
    }
    print(json.dumps(result, indent=2))
