"""MixedReplayBuffer: SB3 real buffer + model pool, mixed sampling, slices, pickling."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch
from gymnasium import spaces

from sb3_mbrl import MixedReplayBuffer

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-2.0, 2.0, (2,), np.float32)


def _buffer(device: torch.device, n_envs: int = 1, **kw) -> MixedReplayBuffer:
    return MixedReplayBuffer(100, OBS, ACT, device=device, n_envs=n_envs, **kw)


def _fill_real(buf: MixedReplayBuffer, steps: int, timeout_at: int | None = None) -> None:
    for t in range(steps):
        obs = np.full((buf.n_envs, 3), t, np.float32)
        infos = [{"TimeLimit.truncated": t == timeout_at} for _ in range(buf.n_envs)]
        done = np.full(buf.n_envs, t == timeout_at or t == 3, np.float32)
        buf.add(obs, obs + 1, np.zeros((buf.n_envs, 2)), np.ones(buf.n_envs), done, infos)


def _model_rows(n: int, start: float = 1000.0) -> tuple[torch.Tensor, ...]:
    obs = torch.arange(n, dtype=torch.float32)[:, None].expand(n, 3) + start
    done = torch.arange(n) % 2 == 0
    return obs, torch.full((n, 2), 0.5), obs + 0.1, -torch.ones(n), done


class TestMixedReplayBuffer:
    def test_real_only_until_pool_has_rows(self, device: torch.device) -> None:
        buf = _buffer(device, model_buffer_size=50, real_ratio=0.25)
        _fill_real(buf, 10)
        batch = buf.sample(64)
        assert batch.observations.shape == (64, 3)
        assert bool((batch.observations < 100).all())  # all real
        assert buf.num_real_samples(64) == 64

    @pytest.mark.parametrize("n_envs", [1, 3])
    def test_mixed_batch_has_real_fraction(self, device: torch.device, n_envs: int) -> None:
        np.random.seed(0)  # noqa: NPY002  (SB3 samples with the global generator)
        buf = _buffer(device, n_envs=n_envs, model_buffer_size=50, real_ratio=0.25)
        _fill_real(buf, 10)
        buf.add_model_rows(*_model_rows(20))
        batch = buf.sample(200)
        is_model = batch.observations[:, 0] >= 1000
        assert int((~is_model).sum()) == 50  # round(0.25 * 200) real rows
        assert int(is_model.sum()) == 150
        assert batch.observations.device.type == device.type
        assert batch.rewards.shape == batch.dones.shape == (200, 1)
        # model rows keep their own reward and next obs (not mixed up with real fields)
        assert bool((batch.rewards[is_model] == -1).all())
        torch.testing.assert_close(
            batch.next_observations[is_model], batch.observations[is_model] + 0.1
        )

    def test_model_rows_carry_terminations_and_no_timeouts(self, device: torch.device) -> None:
        buf = _buffer(device, model_buffer_size=50, real_ratio=0.0)
        _fill_real(buf, 5)
        obs, act, nxt, rew, done = _model_rows(20)
        buf.add_model_rows(obs, act, nxt, rew, done)
        pool = buf.model_pool()
        assert torch.equal(pool["dones"].cpu(), done.float())
        assert bool((pool["timeouts"] == 0).all())
        batch = buf.sample(500)
        expected = (batch.observations[:, 0] - 1000).long() % 2 == 0
        assert torch.equal(batch.dones[:, 0].bool(), expected)

    def test_real_timeouts_are_not_terminations(self, device: torch.device) -> None:
        # SB3 semantics: a time-limit truncation is stored as done but sampled as not done.
        buf = _buffer(device)
        _fill_real(buf, 8, timeout_at=5)
        _obs, _act, _nxt, _rew, done = buf.real_transitions()
        assert done[3] == 1 and done[5] == 0
        batch = buf.sample(400)
        t = batch.observations[:, 0].long()
        assert bool((batch.dones[t == 5] == 0).all()) and bool((batch.dones[t == 3] == 1).all())

    def test_ring_writes_slices_and_keeps_newest(self, device: torch.device) -> None:
        buf = _buffer(device, model_buffer_size=8)
        buf.add_model_rows(*_model_rows(5, start=0))
        buf.add_model_rows(*_model_rows(5, start=100))  # wraps around
        assert buf.model_size() == 8 and buf.model_full
        kept = buf.model_pool()["observations"][:, 0].cpu().tolist()
        assert kept == [2.0, 3.0, 4.0, 100.0, 101.0, 102.0, 103.0, 104.0]
        buf.add_model_rows(*_model_rows(20, start=500))  # more rows than capacity
        assert buf.model_pool()["observations"][:, 0].cpu().tolist() == [
            512.0 + i for i in range(8)
        ]

    def test_resize_keeps_newest_rows(self, device: torch.device) -> None:
        buf = _buffer(device, model_buffer_size=10)
        buf.add_model_rows(*_model_rows(7, start=0))
        buf.resize_model_pool(4)
        assert buf.model_pool()["observations"][:, 0].cpu().tolist() == [3.0, 4.0, 5.0, 6.0]
        buf.resize_model_pool(30)
        assert buf.model_size() == 4 and buf.model_buffer_size == 30
        buf.add_model_rows(*_model_rows(2, start=50))
        assert buf.model_pool()["observations"][:, 0].cpu().tolist() == [3, 4, 5, 6, 50, 51]

    def test_pickles_with_both_pools(self, device: torch.device) -> None:
        buf = _buffer(device, model_buffer_size=50, real_ratio=0.5)
        _fill_real(buf, 10)
        buf.add_model_rows(*_model_rows(20))
        clone = pickle.loads(pickle.dumps(buf))
        assert clone.size() == 10 and clone.model_size() == 20 and clone.real_ratio == 0.5
        np.testing.assert_array_equal(clone.observations, buf.observations)
        for key, value in buf.model_pool().items():
            torch.testing.assert_close(clone.model_pool()[key], value)

    def test_device_move_moves_pool(self) -> None:
        buf = _buffer(torch.device("cpu"), model_buffer_size=5)
        buf.device = torch.device("cpu")
        assert buf.model_observations.device.type == "cpu"

    def test_bad_input_fails_early(self, device: torch.device) -> None:
        with pytest.raises(TypeError, match="make_env"):
            MixedReplayBuffer(10, spaces.Dict({"observation": OBS}), ACT, device=device)
        with pytest.raises(ValueError, match="optimize_memory_usage"):
            MixedReplayBuffer(
                10, OBS, ACT, optimize_memory_usage=True, handle_timeout_termination=False
            )
        buf = _buffer(device, model_buffer_size=5)
        obs, act, nxt, rew, done = _model_rows(4)
        with pytest.raises(ValueError, match="action"):
            buf.add_model_rows(obs, act[:, :1], nxt, rew, done)

    def test_latest_transitions_wrap_around(self, device: torch.device) -> None:
        buf = MixedReplayBuffer(5, OBS, ACT, device=device)
        _fill_real(buf, 7)  # ring of 5: holds steps 2..6, newest at index 1
        obs, *_ = buf.latest_transitions(3)
        assert obs[:, 0].tolist() == [4.0, 5.0, 6.0]
        assert buf.real_transitions()[0].shape == (5, 3)
