"""ModelPool and MixedReplayBuffer: the model pool beside the user's own SB3 real buffer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer

from sb3_mbrl import MixedReplayBuffer, ModelPool
from torchrl_mbrl._common.serialization import CheckpointError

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


class _LinearModel:
    """next = obs + action (reward = obs[:, 0]); rows with obs[:, 0] == bad are NaN."""

    def __init__(self, bad: float | None = None) -> None:
        self.bad = bad
        self.calls: list[int] = []

    def sample(self, obs, action, member=None, *, propagation="ts1", generator=None,
               allow_nonfinite=False):
        self.calls.append(obs.shape[0])
        nxt = obs + action
        if self.bad is not None:
            nxt[obs[:, 0] == self.bad] = float("nan")
        return nxt, obs[:, 0].clone(), torch.zeros(obs.shape[0], dtype=torch.long)


class TestBranches:
    """torchrl_mbrl.models.branches.rollout_branches against hand-worked cases."""

    @staticmethod
    def _rollout(model: _LinearModel, start: torch.Tensor, length: int, **kw):
        from torchrl_mbrl.models.branches import rollout_branches

        return list(rollout_branches(
            start, length, policy=lambda obs: torch.ones(obs.shape[0], 1),
            model=model, to_env_action=lambda a: 2 * a,
            termination=lambda obs, action, nxt: nxt[:, 0] >= 4.0, **kw,
        ))  # fmt: skip

    def test_drop_ended_keeps_running_rows_only(self) -> None:
        # starts 0, 1, 3 step by +2: row 3 terminates at once (5 >= 4), row 1 after its
        # second step (1 -> 3 -> 5), row 0 after its second (0 -> 2 -> 4)
        model = _LinearModel()
        steps = self._rollout(model, torch.tensor([[0.0], [1.0], [3.0]]), 5)
        assert len(steps) == 2 and model.calls == [3, 2]
        first, second = steps[0].step, steps[1].step
        assert first.next_obs[:, 0].tolist() == [2.0, 3.0, 5.0]
        assert first.done.tolist() == [False, False, True]
        assert first.action.tolist() == [[1.0]] * 3 and first.env_action.tolist() == [[2.0]] * 3
        assert second.obs[:, 0].tolist() == [2.0, 3.0] and second.done.all()
        assert second.reward.tolist() == [2.0, 3.0]

    def test_non_finite_and_refused_rows_end_their_branch(self) -> None:
        model = _LinearModel(bad=1.0)
        steps = self._rollout(
            model, torch.tensor([[0.0], [1.0], [-8.0]]), 3,
            accept=lambda state, action: state[:, 0] > -5.0,
        )  # fmt: skip
        assert (steps[0].num_nonfinite, steps[0].num_rejected) == (1, 1)
        assert steps[0].step.obs[:, 0].tolist() == [0.0]  # the only row kept
        assert torch.isfinite(steps[0].step.next_obs).all()
        assert model.calls == [3, 1]

    def test_masked_rows_stay_in_place(self) -> None:
        model = _LinearModel()
        steps = self._rollout(model, torch.tensor([[0.0], [3.0]]), 4, drop_ended=False)
        # every row is stepped until none is alive; row 1 ends at step 0, row 0 at step 1
        assert model.calls == [2, 2] and len(steps) == 2
        assert [s.alive.tolist() for s in steps] == [[True, True], [True, False]]
        returns = sum(torch.where(s.alive, s.step.reward, 0.0) for s in steps)
        assert returns.tolist() == [0.0 + 2.0, 3.0]
