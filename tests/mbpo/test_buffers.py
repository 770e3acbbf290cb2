"""ModelPool and MixedReplayBuffer: the model pool beside the user's own SB3 real buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer

from sb3_mbrl import MixedReplayBuffer, ModelPool

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-2.0, 2.0, (2,), np.float32)
DICT_OBS = spaces.Dict(
    {"vec": spaces.Box(-1.0, 1.0, (2,), np.float32), "img": spaces.Box(0, 255, (1, 4, 4), np.uint8)}
)


def _fill_real(buf: ReplayBuffer, steps: int, timeout_at: int | None = None) -> None:
    for t in range(steps):
        obs = np.full((buf.n_envs, 3), t, np.float32)
        infos = [{"TimeLimit.truncated": t == timeout_at} for _ in range(buf.n_envs)]
        done = np.full(buf.n_envs, t == timeout_at or t == 3, np.float32)
        buf.add(obs, obs + 1, np.zeros((buf.n_envs, 2)), np.ones(buf.n_envs), done, infos)


def _model_rows(n: int, start: float = 1000.0) -> tuple[torch.Tensor, ...]:
    obs = torch.arange(n, dtype=torch.float32)[:, None].expand(n, 3) + start
    done = torch.arange(n) % 2 == 0
    return obs, torch.full((n, 2), 0.5), obs + 0.1, -torch.ones(n), done


def _mixed(
    device: torch.device, pool_size: int = 50, ratio: float = 0.25, **kw
) -> MixedReplayBuffer:
    real = kw.pop("real", None) or ReplayBuffer(100, OBS, ACT, device=device)
    return MixedReplayBuffer(real, ModelPool(OBS, 2, pool_size, device=device), real_ratio=ratio)


class TestMixedReplayBuffer:
    def test_real_only_until_pool_has_rows(self, device: torch.device) -> None:
        buf = _mixed(device)
        _fill_real(buf.real, 10)
        batch = buf.sample(64)
        assert batch.observations.shape == (64, 3)
        assert bool((batch.observations < 100).all())

    @pytest.mark.parametrize("n_envs", [1, 2])
    def test_mixed_batch_has_real_fraction(self, device: torch.device, n_envs: int) -> None:
        real = ReplayBuffer(100, OBS, ACT, device=device, n_envs=n_envs)
        buf = _mixed(device, real=real)
        _fill_real(real, 10)
        buf.pool.add(*_model_rows(20))
        batch = buf.sample(64)
        assert buf.num_real_samples(64) == 16
        assert bool((batch.observations[:16] < 100).all())
        assert bool((batch.observations[16:] >= 1000).all())
        assert batch.observations.device.type == device.type

    def test_real_timeouts_are_not_terminations(self, device: torch.device) -> None:
        buf = _mixed(device, ratio=1.0)
        _fill_real(buf.real, 10, timeout_at=5)
        batch = buf.sample(256)
        obs, done = batch.observations[:, 0], batch.dones[:, 0]
        assert bool((done[obs == 5] == 0).all()) and bool((done[obs == 3] == 1).all())

    def test_composes_n_step_buffer_with_one_step_model_rows(self, device: torch.device) -> None:
        real = NStepReplayBuffer(100, OBS, ACT, device=device, n_steps=3, gamma=0.9)
        buf = MixedReplayBuffer(real, ModelPool(OBS, 2, 50, device=device), 0.5, gamma=0.9)
        _fill_real(real, 20)
        buf.pool.add(*_model_rows(20))
        batch = buf.sample(64)
        assert batch.discounts is not None
        # model rows are one-step: discount gamma; real rows are the n-step buffer's own
        torch.testing.assert_close(batch.discounts[32:], torch.full((32, 1), 0.9, device=device))
        assert bool((batch.discounts[:32] <= 0.9 + 1e-6).all())

    def test_dict_real_buffer_and_pool_concatenate_per_key(self, device: torch.device) -> None:
        real = DictReplayBuffer(50, DICT_OBS, ACT, device=device)
        for _ in range(10):
            o = {"vec": np.zeros((1, 2), np.float32), "img": np.zeros((1, 1, 4, 4), np.uint8)}
            real.add(o, o, np.zeros((1, 2)), np.zeros(1), np.zeros(1), [{}])
        pool = ModelPool(DICT_OBS, 2, 10, device=device)
        o = {"vec": torch.ones(5, 2), "img": torch.full((5, 1, 4, 4), 7, dtype=torch.uint8)}
        pool.add(o, torch.zeros(5, 2), o, torch.zeros(5), torch.zeros(5))
        batch = MixedReplayBuffer(real, pool, 0.5).sample(8)
        assert batch.observations["img"].dtype == torch.uint8
        assert batch.observations["vec"][:4].abs().sum() == 0
        assert bool((batch.observations["vec"][4:] == 1).all())

    def test_real_must_be_an_sb3_buffer(self) -> None:
        with pytest.raises(TypeError, match="ReplayBuffer"):
            MixedReplayBuffer(object(), ModelPool(OBS, 2))  # type: ignore[arg-type]
        with pytest.raises(ValueError, match="real_ratio"):
            _mixed(torch.device("cpu"), ratio=1.5)
