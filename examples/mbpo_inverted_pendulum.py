"""MBPO on InvertedPendulum-v5 from its preset: balances (return 1000) within 3,000 env steps.

Run:  python examples/mbpo_inverted_pendulum.py
``MBPO("MlpPolicy", "InvertedPendulum-v5")`` takes ``MBPOConfig.preset("InvertedPendulum-v5")``,
the MBPO paper's InvertedPendulum configuration (one-step branches, 100,000 per 250 steps, 10
SAC updates per step, target entropy -0.05) with [64, 64] SAC nets and a 3 x 200 ensemble,
exactly what ``mbrl train mbpo --env InvertedPendulum-v5`` builds.
"""

from __future__ import annotations

from sb3_mbrl import MBPO

if __name__ == "__main__":
    agent = MBPO("MlpPolicy", "InvertedPendulum-v5", seed=0, out_dir="runs/mbpo_ip")
    print("config:", agent.config.flat())
    agent.learn(progress_bar=True)  # the preset's budget: config.steps = 3000 env steps
    for row in agent.history:  # one row per epoch (250 env steps): deterministic evaluation
        print(f"epoch {row['epoch']}: {row['env_steps']} env steps, return {row['return']:.1f}")
    reloaded = MBPO.load("runs/mbpo_ip")  # the run directory: agent.zip, with the model
    print("reloaded model elites:", reloaded.dynamics_model.elite_indices.tolist())
    # reloaded.learn(1000) would continue the same run (rows, buffer, generators) from there
