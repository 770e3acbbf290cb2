"""MBPO on Hopper-v5 with the paper's Hopper configuration.

Run:  python examples/mbpo_hopper.py --steps 100000
(Hours on a CPU. ``--rollout-batch-size`` trades model-data volume for speed.)
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.callbacks import EvalCallback
from stable_baselines3.common.monitor import Monitor

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=100_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollout-batch-size", type=int, default=100_000)
    p.add_argument("--out", default="runs/mbpo_hopper")
    args = p.parse_args()

    model = MBPO(
        "MlpPolicy",
        make_env("Hopper-v5", seed=args.seed),
        rollout_schedule=(20, 100, 1, 15),  # length 1 until epoch 20, then up to 15 by epoch 100
        epoch_length=1000,
        model_train_freq=250,
        rollout_batch_size=args.rollout_batch_size,
        real_ratio=0.05,
        model_retain_epochs=1,
        num_members=7,
        num_elites=5,
        gradient_steps=20,
        learning_starts=5000,  # random exploration steps before the first model fit
        seed=args.seed,
        verbose=1,
    )
    # Hopper's termination (unhealthy state) comes from its registered Task.
    evaluation = EvalCallback(
        Monitor(make_env("Hopper-v5", seed=args.seed + 100)),
        eval_freq=5000,
        n_eval_episodes=5,
        log_path=args.out,
        best_model_save_path=args.out,
    )
    model.learn(args.steps, callback=evaluation, progress_bar=True)
    model.save(f"{args.out}/final.zip")
