"""MBPO on InvertedPendulum-v5: balances (return 1000) within a few thousand env steps.

Run:  python examples/mbpo_inverted_pendulum.py --steps 3000
MBPO is used exactly like SB3's SAC; only the class name and the model-based knobs change.
"""

from __future__ import annotations

import argparse

from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.monitor import Monitor

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

if __name__ == "__main__":
    p = argparse.ArgumentParser()
    p.add_argument("--steps", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="runs/mbpo_inverted_pendulum.zip")
    args = p.parse_args()

    env = make_env("InvertedPendulum-v5", seed=args.seed)
    model = MBPO(
        "MlpPolicy",
        env,
        # the MBPO paper's InvertedPendulum configuration:
        rollout_schedule=1,  # one-step branches
        rollout_batch_size=100_000,  # branches started every model_train_freq env steps
        model_train_freq=250,
        epoch_length=250,  # the model pool keeps the latest refit's branches
        real_ratio=0.05,  # 5% real data in every SAC minibatch, 95% model data
        gradient_steps=10,  # SAC updates per env step
        learning_starts=500,
        small_data_scaling=False,  # the paper's settings from the first fit (500 real steps)
        target_entropy=-0.05,  # SAC's entropy target (SB3's "auto" would be -1)
        policy_kwargs=dict(net_arch=[64, 64]),  # the recorded benchmark's nets
        ensemble_kwargs=dict(hidden_sizes=(200, 200, 200), trainer_kwargs=dict(max_epochs=50)),
        seed=args.seed,
        verbose=1,
    )
    # termination of model branches: the registered Task of InvertedPendulum-v5 (|angle| > 0.2)
    model.learn(args.steps, progress_bar=True)
    mean, std = evaluate_policy(model, Monitor(make_env("InvertedPendulum-v5", seed=123)), 10)
    print(f"evaluation return after {args.steps} env steps: {mean:.1f} +/- {std:.1f}")
    print("model holdout NLL:", model.model_stats.get("holdout_nll"))
    model.save(args.out)
    reloaded = MBPO.load(args.out)  # the dynamics model (and its optimiser) come back too
    print("reloaded model elites:", reloaded.dynamics_model.elite_indices.tolist())
