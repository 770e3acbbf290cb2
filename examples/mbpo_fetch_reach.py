"""MBPO vs SAC, both with ``MultiInputPolicy`` + ``HerReplayBuffer``, on FetchReach-v4 (sparse).

Both agents are ``MBPO("MultiInputPolicy", "FetchReach-v4")`` (the env's preset); the SAC + HER
baseline is the same config with ``model_based=False`` and SB3's one update per env step.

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
    # MBPO: the FetchReach-v4 preset (MultiInputPolicy + HER, gamma 0.95, 500 random steps, 10
    # updates per step, 1-step branches, 20,000 per 250 steps, a 3 x 200 ensemble capped at 50
    # epochs). SAC + HER: the same real-data settings with SB3's 1 update per step. The success
    # rate is measured below, so the agents' own per-epoch evaluation is off.
    if algo == "sac":
        return MBPO(
            "MultiInputPolicy", ENV_ID, seed=seed, model_based=False, gradient_steps=1,
            eval_episodes=0,
        )  # fmt: skip
    return MBPO("MultiInputPolicy", ENV_ID, seed=seed, eval_episodes=0)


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
