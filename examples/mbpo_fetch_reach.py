"""MBPO on Gymnasium-Robotics FetchReachDense-v4 through the task layer's goal flattening.

``make_env`` flattens the goal dict into ``[observation, achieved_goal, desired_goal]`` (a
plain Box), so ``MlpPolicy`` and the dynamics model see one vector; the registered Task knows
where the goal slices are. A raw ``gymnasium.make("FetchReachDense-v4")`` is refused by MBPO
with a message pointing at ``make_env``.

Run:  python examples/mbpo_fetch_reach.py --steps 5000
"""

from __future__ import annotations

import argparse

import numpy as np

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()

    env = make_env("FetchReachDense-v4", seed=args.seed)
    print("flat observation space:", env.observation_space.shape)
    model = MBPO(
        "MlpPolicy",
        env,
        rollout_schedule=1,
        rollout_batch_size=5000,
        model_train_freq=250,
        gradient_steps=10,
        learning_starts=500,
        ensemble_kwargs=dict(hidden_sizes=(200, 200, 200), trainer_kwargs=dict(max_epochs=50)),
        seed=args.seed,
        verbose=1,
    )
    model.learn(args.steps, progress_bar=True)

    eval_env = make_env("FetchReachDense-v4", seed=args.seed + 100)
    successes, returns = [], []
    for _ in range(10):
        obs, _ = eval_env.reset()
        total, done = 0.0, False
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, info = eval_env.step(action)
            total += float(reward)
            done = terminated or truncated
        successes.append(float(info.get("is_success", 0.0)))
        returns.append(total)
    print(f"success rate {np.mean(successes):.2f}, mean return {np.mean(returns):.2f}")
