"""torchrl_mbrl.data.pool: the model-branch pool (ring buffer, devices, checkpoints) and the
real/model mixing rule."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces

from torchrl_mbrl._common.serialization import CheckpointError
from torchrl_mbrl.data import ModelPool

OBS = spaces.Box(-np.inf, np.inf, (3,), np.float32)
ACT = spaces.Box(-2.0, 2.0, (2,), np.float32)
DICT_OBS = spaces.Dict(
    {"vec": spaces.Box(-1.0, 1.0, (2,), np.float32), "img": spaces.Box(0, 255, (1, 4, 4), np.uint8)}
)


def _model_rows(n: int, start: float = 1000.0) -> tuple[torch.Tensor, ...]:
    obs = torch.arange(n, dtype=torch.float32)[:, None].expand(n, 3) + start
    done = torch.arange(n) % 2 == 0
    return obs, torch.full((n, 2), 0.5), obs + 0.1, -torch.ones(n), done


class TestModelPool:
    def test_ring_writes_slices_and_keeps_newest(self, device: torch.device) -> None:
        pool = ModelPool(OBS, 2, 10, device=device)
        pool.add(*_model_rows(7, start=0.0))
        pool.add(*_model_rows(7, start=100.0))  # wraps around
        assert pool.size() == 10 and pool.full
        first = pool.rows()["observations"][:, 0]
        assert first.tolist() == [4.0, 5.0, 6.0, *(100.0 + i for i in range(7))]
        pool.add(*_model_rows(25, start=500.0))  # more than the capacity: the newest 10
        assert pool.rows()["observations"][:, 0].tolist() == [515.0 + i for i in range(10)]

    def test_rows_carry_terminations_and_no_timeouts(self, device: torch.device) -> None:
        pool = ModelPool(OBS, 2, 10, device=device)
        pool.add(*_model_rows(4))
        rows = pool.rows()
        assert rows["dones"].tolist() == [1.0, 0.0, 1.0, 0.0]
        assert rows["timeouts"].tolist() == [0.0] * 4

    def test_resize_keeps_newest_rows(self, device: torch.device) -> None:
        pool = ModelPool(OBS, 2, 10, device=device)
        pool.add(*_model_rows(8, start=0.0))
        pool.resize(3)
        assert pool.capacity == 3 and pool.rows()["observations"][:, 0].tolist() == [5.0, 6.0, 7.0]
        pool.resize(20)
        assert pool.size() == 3

    def test_non_finite_rows_are_cut_and_counted(self, device: torch.device) -> None:
        # issue 16: model branches with NaN/inf are never stored
        pool = ModelPool(OBS, 2, 10, device=device)
        obs, act, nxt, rew, done = _model_rows(5)
        nxt = nxt.clone()
        nxt[1, 2] = float("nan")
        rew = rew.clone()
        rew[3] = float("inf")
        assert pool.add(obs, act, nxt, rew, done) == 2
        rows = pool.rows()
        assert pool.size() == 3 and rows["observations"][:, 0].tolist() == [1000.0, 1002.0, 1004.0]
        assert all(bool(torch.isfinite(v).all()) for v in rows.values())  # type: ignore[arg-type]

    def test_dict_observations_keep_layout_and_dtype(self, device: torch.device) -> None:
        pool = ModelPool(DICT_OBS, 2, 8, device=device)
        obs = {
            "vec": torch.randn(4, 2),
            "img": torch.randint(0, 255, (4, 1, 4, 4), dtype=torch.uint8),
        }
        pool.add(obs, torch.zeros(4, 2), obs, torch.zeros(4), torch.zeros(4))
        rows = pool.rows()
        assert rows["observations"]["img"].dtype == torch.uint8  # type: ignore[index]
        torch.testing.assert_close(rows["observations"]["vec"].cpu(), obs["vec"])  # type: ignore[index]

    def test_bad_shapes_fail_early(self, device: torch.device) -> None:
        pool = ModelPool(OBS, 2, 8, device=device)
        obs, act, nxt, rew, done = _model_rows(4)
        with pytest.raises(ValueError, match="obs"):
            pool.add(obs[:, :2], act, nxt, rew, done)
        with pytest.raises(ValueError, match="action"):
            pool.add(obs, act[:, :1], nxt, rew, done)
        with pytest.raises(ValueError, match="one entry per row"):
            pool.add(obs, act, nxt, rew[:3], done)

    def test_save_load_round_trip_without_unpickling(self, tmp_path: Path) -> None:
        pool = ModelPool(DICT_OBS, 2, 8)
        obs = {
            "vec": torch.randn(5, 2),
            "img": torch.randint(0, 255, (5, 1, 4, 4), dtype=torch.uint8),
        }
        pool.add(obs, torch.rand(5, 2), obs, torch.randn(5), torch.ones(5))
        pool.save(tmp_path / "pool.pt")
        # the file loads with torch's weights_only loader: no object is unpickled
        torch.load(tmp_path / "pool.pt", weights_only=True)
        other = ModelPool(DICT_OBS, 2, 0)
        other.load(tmp_path / "pool.pt")
        assert other.capacity == 8 and other.size() == 5
        for key in ("actions", "rewards", "dones"):
            torch.testing.assert_close(other.rows()[key], pool.rows()[key])
        for key in ("vec", "img"):
            assert torch.equal(other.rows()["observations"][key], obs[key])  # type: ignore[index]

    def test_load_refuses_other_files(self, tmp_path: Path) -> None:
        torch.save({"a": torch.zeros(1)}, tmp_path / "other.pt")
        with pytest.raises(CheckpointError):
            ModelPool(OBS, 2).load(tmp_path / "other.pt")


class TestMixingRule:
    def test_real_rows_of_a_minibatch(self) -> None:
        from torchrl_mbrl.data import real_batch_size

        assert real_batch_size(256, 0.05, pool_size=10) == 13  # round(12.8)
        assert real_batch_size(256, 0.05, pool_size=0) == 256  # the pool is empty: all real
        assert real_batch_size(10, 0.0, pool_size=10) == 0
        assert real_batch_size(10, 0.0, pool_size=10, min_real=1) == 1  # the value learner's

    def test_one_pool_class(self) -> None:
        from torchrl_mbrl.data.pool import ModelPool as DataPool

        assert ModelPool is DataPool
