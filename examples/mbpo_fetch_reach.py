"""MBPO vs SAC, both with ``MultiInputPolicy`` + ``HerReplayBuffer``, on FetchReach-v4 (sparse).

The goal dict goes to the policy as it is; MBPO's dynamics model predicts ``observation`` and
``achieved_goal`` (``desired_goal`` is carried unchanged through a branch) and scores model
transitions with the env's own vectorised ``compute_reward``. HER relabels the real fraction
of each minibatch exactly as under SAC. Termination: FetchReach never terminates (the
registered Task says so).

Every ``--eval-freq`` env steps both agents are evaluated (``--eval-episodes`` episodes,
deterministic actions) and the success rate is printed side by side, for each seed.

Run:  python examples/mbpo_fetch_reach.py --steps 5000 --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import time
from typing import Any

import gymnasium as gym
import gymnasium_robotics
import numpy as np
from stable_baselines3 import SAC, HerReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback

from sb3_mbrl import MBPO

ENV_ID = "FetchReach-v4"


def success_rate(model: Any, env: gym.Env, episodes: int) -> float:
    wins = []
    for _ in range(episodes):
        obs, _ = env.reset()
        done, info = False, {}
        while not done:
            action, _ = model.predict(obs, deterministic=True)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        wins.append(float(info.get("is_success", 0.0)))
    return float(np.mean(wins))


class Evaluate(BaseCallback):
    def __init__(self, env: gym.Env, freq: int, episodes: int) -> None:
        super().__init__()
        self.env, self.freq, self.episodes = env, freq, episodes
        self.rows: list[tuple[int, float]] = []

    def _on_step(self) -> bool:
        if self.num_timesteps % self.freq == 0:
            self.rows.append(
                (self.num_timesteps, success_rate(self.model, self.env, self.episodes))
            )
        return True


def make_agent(algo: str, seed: int) -> Any:
    env = gym.make(ENV_ID)
    common: dict[str, Any] = dict(
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        learning_starts=500,
        gamma=0.95,
        seed=seed,
    )
    if algo == "sac":
        return SAC("MultiInputPolicy", env, **common)
    return MBPO(
        "MultiInputPolicy",
        env,
        gradient_steps=10,
        rollout_schedule=1,
        rollout_batch_size=20_000,
        model_train_freq=250,
        epoch_length=250,
        ensemble_kwargs=dict(hidden_sizes=(200, 200, 200), trainer_kwargs=dict(max_epochs=50)),
        small_data_scaling=False,
        **common,
    )


if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=5000)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--eval-freq", type=int, default=500)
    p.add_argument("--eval-episodes", type=int, default=20)
    args = p.parse_args()
    gym.register_envs(gymnasium_robotics)
    for seed in args.seeds:
        curves = {}
        for algo in ("mbpo", "sac"):
            start = time.perf_counter()
            agent = make_agent(algo, seed)
            callback = Evaluate(gym.make(ENV_ID), args.eval_freq, args.eval_episodes)
            agent.learn(args.steps, callback=callback)
            curves[algo] = callback.rows
            print(f"seed {seed} {algo}: {time.perf_counter() - start:.0f} s")
        print(f"seed {seed}: env steps | MBPO+HER success | SAC+HER success")
        for (steps, mbpo), (_, sac) in zip(curves["mbpo"], curves["sac"]):
            print(f"  {steps:6d} | {mbpo:.2f} | {sac:.2f}")
