"""MBPO's three lenses: each epoch row carries the shared keys; logging them changes nothing."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import HerReplayBuffer
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.envs import BitFlippingEnv
from stable_baselines3.common.logger import configure
from test_mbpo import tiny

from sb3_mbrl import MBPO
from torchrl_mbrl.diagnostics.lenses import LENS_KEYS

#: keys every refit after the first one measures on a Pendulum run
MEASURED = list(LENS_KEYS)


class Balance(gym.Env):
    """1-D balance: ``s' = 1.05 s + 0.1 a + noise``, reward 1 per step alive, terminates at
    ``|s| > 1`` and truncates after 40 steps (both kinds of episode end in a short run)."""

    def __init__(self) -> None:
        self.observation_space = spaces.Box(-5.0, 5.0, (1,), np.float32)
        self.action_space = spaces.Box(-2.0, 2.0, (1,), np.float32)
        self._s = np.zeros(1, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._s = self.np_random.uniform(-0.3, 0.3, 1).astype(np.float32)
        self._t = 0
        return self._s.copy(), {}

    def step(self, action: np.ndarray):
        noise = 0.02 * self.np_random.normal(size=1)
        self._s = (1.05 * self._s + 0.1 * np.asarray(action) + noise).astype(np.float32)
        self._t += 1
        return self._s.copy(), 1.0, bool(abs(self._s[0]) > 1.0), self._t >= 40, {}


def _balance_termination(obs: torch.Tensor, act: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
    return nxt[..., 0].abs() > 1.0


@pytest.fixture(scope="module")
def pendulum(tmp_path_factory: pytest.TempPathFactory) -> tuple[MBPO, Path]:
    out = tmp_path_factory.mktemp("sb3_logs")
    agent = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
    agent.set_logger(configure(str(out), ["csv"]))
    agent.learn(300, log_interval=1)
    return agent, out


class TestRows:
    def test_rows_after_a_refit_carry_every_lens_key(self, pendulum: tuple[MBPO, Path]) -> None:
        agent, _ = pendulum
        rows = agent.history
        assert [r["epoch"] for r in rows] == [0, 1, 2]
        # epoch 0 ends at the first fit: holdout keys only; later refits score fresh data
        assert "fidelity/fresh_mse" not in rows[0] and "decision/exploitation_gap" not in rows[1]
        for row in rows[2:]:
            missing = [k for k in MEASURED if k not in row]
            assert missing in ([], ["uncertainty/error_rank_corr"]), missing
            assert row["decision/exploitation_gap"] == pytest.approx(
                row["decision/predicted_return"] - row["decision/realised_return"]
            )
            assert 0.0 <= row["decision/off_support_fraction"] <= 1.0
            assert 0.0 <= row["uncertainty/coverage_50"] <= row["uncertainty/coverage_90"] <= 1.0
            # the existing keys stay, beside the new ones
            assert "model/fresh_obs_mse" in row and "model/holdout_nll" in row
            assert row["fidelity/holdout_nll"] == row["model/holdout_nll"]
        # Pendulum's rewards are in [-16.3, 0]: ten steps of them
        assert -164.0 < rows[-1]["decision/realised_return"] < 0.0

    def test_sb3_logger_gets_the_same_keys(self, pendulum: tuple[MBPO, Path]) -> None:
        agent, _ = pendulum
        logged = agent.logger.name_to_value  # recorded at the refit, not yet dumped
        for key in agent.history[-1]:
            if key.split("/")[0] in ("fidelity", "uncertainty", "decision"):
                assert logged[key] == pytest.approx(agent.history[-1][key], rel=1e-6), key

    def test_lens_keys_are_off_with_lenses_false_and_the_run_is_the_same(
        self, pendulum: tuple[MBPO, Path]
    ) -> None:
        agent, _ = pendulum
        plain = MBPO("MlpPolicy", "Pendulum-v1", **tiny(lenses=False)).learn(300)
        assert not any("/" in k and not k.startswith("model/") for k in plain.history[-1])
        # the lenses draw from their own stream: returns, weights and the buffer are unchanged
        assert [r.get("return") for r in plain.history] == [r.get("return") for r in agent.history]
        for a, b in zip(plain.policy.parameters(), agent.policy.parameters()):
            assert torch.equal(a, b)
        for a, b in zip(plain.dynamics_model.parameters(), agent.dynamics_model.parameters()):
            assert torch.equal(a, b)
        np.testing.assert_array_equal(
            plain.replay_buffer.observations, agent.replay_buffer.observations
        )

    def test_resumed_run_logs_the_same_lens_rows(self, tmp_path: Path) -> None:
        full = MBPO("MlpPolicy", "Pendulum-v1", out_dir=tmp_path / "a", **tiny()).learn(300)
        MBPO("MlpPolicy", "Pendulum-v1", out_dir=tmp_path / "b", **tiny()).learn(200)
        resumed = MBPO.load(tmp_path / "b").learn(100)  # the episode-end checkpoint at 200
        assert len(resumed.history) == len(full.history) == 3
        assert "decision/exploitation_gap" in resumed.history[-1]  # measured after the resume
        for a, b in zip(resumed.history, full.history):
            assert {k: a[k] for k in LENS_KEYS if k in a} == {k: b[k] for k in LENS_KEYS if k in b}


def _expected_realised(agent: MBPO, steps: int, horizon: int) -> float:
    """The decision lens' realised return, recomputed from the replay buffer's arrays."""
    rb = agent.replay_buffer
    idx = np.arange(rb.pos - steps, rb.pos)
    rew, dones = rb.rewards[idx], rb.dones[idx]
    terminated = dones * (1 - rb.timeouts[idx])
    sums = []
    for e in range(rb.n_envs):
        ends = np.flatnonzero(dones[:, e]).tolist()
        if not ends or ends[-1] != steps - 1:
            ends.append(steps - 1)
        start = 0
        for end in ends:
            seg = rew[start : end + 1, e]
            term = bool(terminated[end, e])
            for i in range(len(seg)):
                if i + horizon <= len(seg) or term:
                    sums.append(seg[i : i + horizon].sum())
            start = end + 1
    return float(np.mean(sums))


class TestDecisionLens:
    @pytest.fixture(scope="class")
    def balance(self) -> MBPO:
        env = make_vec_env(Balance, n_envs=2, seed=0)
        agent = MBPO(
            "MlpPolicy", env, termination_fn=_balance_termination,
            **tiny(learning_starts=60, model_train_freq=60, epoch_length=60),
        )  # fmt: skip
        return agent.learn(240)

    def test_realised_return_is_the_buffers_reward_sum(self, balance: MBPO) -> None:
        rb = balance.replay_buffer
        assert rb.n_envs == 2 and rb.dones[: rb.pos].sum() > 2
        assert (rb.dones[: rb.pos] * (1 - rb.timeouts[: rb.pos])).sum() > 0  # terminations
        for steps in (60, 120):
            lens = balance.lens_metrics(2 * steps, max_starts=10**6)
            expected = _expected_realised(balance, steps, balance.config.lens_horizon)
            assert lens["decision/realised_return"] == pytest.approx(expected, rel=1e-6)
            # reward 1 per step: the branches' predicted return is a step count in [1, h]
            assert 1.0 <= lens["decision/predicted_return"] <= balance.config.lens_horizon + 0.5

    def test_trajectory_pieces_respect_episode_boundaries(self, balance: MBPO) -> None:
        (obs, _, nxt, _, terminated), segments = balance._fresh_segments(120)
        rows = np.sort(np.concatenate([r for r, _ in segments]))
        np.testing.assert_array_equal(rows, np.arange(240))  # every row in one piece
        dones = balance.replay_buffer.dones[balance.replay_buffer.pos - 120 :].reshape(-1)
        for seg, term in segments:
            assert np.array_equal(nxt[seg[:-1]], obs[seg[1:]])  # contiguous
            assert not dones[seg[:-1]].any()  # no episode end inside a piece
            assert np.all(seg % 2 == seg[0] % 2)  # one env per piece
            assert term == bool(terminated[seg[-1]])

    def test_lens_call_leaves_every_generator_as_it_was(self, balance: MBPO) -> None:
        states = {k: g.get_state() for k, g in balance._generators().items() if k != "lenses"}
        torch_state, np_state = torch.get_rng_state(), np.random.get_state()  # noqa: NPY002
        balance.lens_metrics(120)
        assert all(torch.equal(g.get_state(), states[k])
                   for k, g in balance._generators().items() if k != "lenses")
        assert torch.equal(torch.get_rng_state(), torch_state)
        assert np.array_equal(np.random.get_state()[1], np_state[1])  # noqa: NPY002


def test_goal_env_rows_carry_the_lenses() -> None:
    env = BitFlippingEnv(n_bits=4, continuous=True, max_steps=8)
    agent = MBPO(
        "MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer,
        **tiny(buffer_size=1000, model_train_freq=50, epoch_length=50, learning_starts=50,
               lens_horizon=4),
    )  # fmt: skip
    row: dict[str, Any] = agent.learn(150).history[-1]
    for key in ("fidelity/fresh_nll", "fidelity/open_loop_rmse_h5", "uncertainty/coverage_90",
                "decision/predicted_return", "decision/off_support_fraction"):
        assert key in row and math.isfinite(row[key]), key
    # rewards are the env's compute_reward: -1 per step until the goal, over 4 steps
    assert -4.0 <= row["decision/predicted_return"] <= 0.0
    assert -4.0 <= row["decision/realised_return"] <= 0.0
