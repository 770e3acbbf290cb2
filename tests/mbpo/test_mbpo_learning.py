"""MBPO learns: InvertedPendulum-v5 from its preset on a test's budget balances (return 1000)
where a random policy and the untrained actor (what a frozen actor evaluates to) fall at once."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
import torch

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

ENV_ID = "InvertedPendulum-v5"
# MBPOConfig.for_env(ENV_ID) (the MBPO paper's configuration: one-step branches every 250 env
# steps, 10 SAC updates per env step, 95 % of every minibatch from the model pool, [64, 64] SAC
# nets, a 3 x 200 ensemble) shrunk to a CI budget: 1,500 env steps (preset 3,000), 250 random
# steps (500), 20,000 branches per refit (100,000), a faster SAC (learning rate 2e-3, batch
# 128, tau 0.02: 1000 within 1,000-1,250 env steps instead of 2,500-3,000), no lenses.
BUDGET = 1500
OVERRIDES: dict[str, Any] = dict(
    learning_starts=250, rollout_batch_size=20_000, learning_rate=2e-3, batch_size=128,
    tau=0.02, lenses=False,
)
# Measured (1 torch thread, 2-core Xeon shared with other jobs): seed 0's evaluation returns
# per epoch 7 / 43 / 95 / 1000 / 1000 / 1000 in 110 s CPU (the test: 130 s); seeds 1 and 2:
# 1000 from 1,250 env steps on. A random policy: 5.6 (the test's 20 episodes; 6.1 over 50, at
# most 26); the untrained actor: 7; this run with the actor's optimizer step removed,
# learn(freeze_actor=True): 7 at every epoch (the test fails).
THRESHOLD = 500.0


def learn(seed: int = 0, freeze_actor: bool = False) -> tuple[MBPO, list[dict[str, Any]]]:
    """The test's run, on 1 torch thread. ``freeze_actor`` makes the actor's optimizer step a
    no-op (everything else trains): the check that :data:`THRESHOLD` catches an MBPO whose
    SAC update does not improve the policy (it must then fail the test)."""
    agent = MBPO("MlpPolicy", ENV_ID, seed=seed, **OVERRIDES)
    if freeze_actor:
        agent.actor.optimizer.step = lambda *args, **kwargs: None  # type: ignore[method-assign]
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the measured numbers above; no OpenMP spin on a busy CI box
    try:
        return agent, agent.learn(BUDGET).history
    finally:
        torch.set_num_threads(threads)


def random_policy_return(episodes: int = 20, seed: int = 0) -> float:
    """Mean return of uniform random actions on the env (each episode ends within ~30 steps)."""
    env = make_env(ENV_ID, seed=seed)
    rng = np.random.default_rng(seed)
    returns = []
    for _ in range(episodes):
        env.reset()
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(
                rng.uniform(env.action_space.low, env.action_space.high)
            )
            total += float(reward)
            done = bool(terminated or truncated)
        returns.append(total)
    return float(np.mean(returns))


@pytest.mark.slow
def test_mbpo_balances_inverted_pendulum_where_random_and_untrained_policies_fall() -> None:
    agent, rows = learn(seed=0)
    cfg = agent.config  # the preset is in effect (only OVERRIDES differ from it)
    assert cfg.rollout_schedule == (1,) and cfg.epoch_length == 250
    assert cfg.sac.gradient_steps == 10 and cfg.real_ratio == 0.05
    assert [r["env_steps"] for r in rows] == list(range(250, BUDGET + 1, 250))
    assert rows[-1]["model/model_pool_size"] > 0  # SAC trained on model branches
    returns = [r["return"] for r in rows]
    # the comparison: a random policy, and the untrained actor on the very episodes (seeds) of
    # the last evaluation (a frozen actor evaluates as the untrained one)
    untrained = MBPO("MlpPolicy", ENV_ID, seed=0, **OVERRIDES).evaluate(len(rows) - 1)
    assert untrained is not None
    random_mean = random_policy_return()
    assert random_mean < THRESHOLD / 10 and float(untrained.mean()) < THRESHOLD / 10, (
        random_mean, untrained
    )
    # learned: the last evaluation (5 deterministic episodes) at least THRESHOLD
    assert returns[-1] >= THRESHOLD, (returns, random_mean, untrained)
