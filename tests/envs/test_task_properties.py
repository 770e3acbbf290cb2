"""Property tests for Task.reward / Task.termination batching and their input contract."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchrl_mbrl.envs import get_task, list_tasks

TASK_IDS = list_tasks()
PROPS = settings(max_examples=25, deadline=None,
                 suppress_health_check=[HealthCheck.function_scoped_fixture])


def _draw(task_id: str, batch: tuple[int, ...], seed: int):
    task = get_task(task_id)
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(*batch, task.obs_dim, generator=g)
    nxt = obs + 0.05 * torch.randn(*batch, task.obs_dim, generator=g)
    act = torch.rand(*batch, task.action_dim, generator=g) * 2 - 1
    return task, obs, act, nxt


@pytest.mark.parametrize("task_id", TASK_IDS)
class TestBatching:
    @PROPS
    @given(batch=st.lists(st.integers(1, 4), min_size=0, max_size=3).map(tuple),
           seed=st.integers(0, 2**16))
    def test_any_batch_shape_equals_row_by_row(self, task_id, batch, seed) -> None:
        task, obs, act, nxt = _draw(task_id, batch, seed)
        reward = task.reward(obs, act, nxt)
        done = task.termination(obs, act, nxt)
        assert reward.shape == batch and done.shape == batch and done.dtype == torch.bool
        flat = [task.reward(o, a, n) for o, a, n in zip(
            obs.reshape(-1, task.obs_dim), act.reshape(-1, task.action_dim),
            nxt.reshape(-1, task.obs_dim), strict=True)]
        torch.testing.assert_close(reward.reshape(-1), torch.stack(flat).reshape(-1))

    @PROPS
    @given(n=st.integers(1, 6), seed=st.integers(0, 2**16))
    def test_one_action_broadcasts_over_particles(self, task_id, n, seed) -> None:
        task, obs, act, nxt = _draw(task_id, (n,), seed)
        one = act[:1]
        expanded = task.reward(obs, one.expand(n, -1), nxt)
        torch.testing.assert_close(task.reward(obs, one, nxt), expanded)
        assert torch.equal(task.termination(obs, one, nxt),
                           task.termination(obs, one.expand(n, -1), nxt))

    def test_numpy_and_list_inputs(self, task_id) -> None:
        task, obs, act, nxt = _draw(task_id, (3,), 0)
        ref = task.reward(obs, act, nxt)
        got = task.reward(obs.numpy(), act.numpy(), nxt.numpy())
        torch.testing.assert_close(got, ref)
        torch.testing.assert_close(task.reward(obs[0].tolist(), act[0].tolist(),
                                               nxt[0].tolist()), ref[0])
        assert torch.equal(task.termination(obs.numpy(), act.numpy(), nxt.numpy()),
                           task.termination(obs, act, nxt))

    def test_bad_shapes_are_clear(self, task_id) -> None:
        task, obs, act, nxt = _draw(task_id, (5,), 0)
        with pytest.raises(ValueError, match="0-d value"):
            task.reward(obs[0], torch.tensor(0.0), nxt[0])
        with pytest.raises(ValueError, match="do not broadcast"):
            task.reward(obs, torch.zeros(4, task.action_dim), nxt)
        with pytest.raises(ValueError, match="do not broadcast"):
            task.termination(obs, torch.zeros(4, task.action_dim), nxt)
        with pytest.raises(ValueError, match="last dim"):
            task.reward(obs[..., :-1], act, nxt)

    @PROPS
    @given(dim=st.integers(0, 40), value=st.sampled_from([float("nan"), float("inf"),
                                                          -float("inf")]))
    def test_nonfinite_next_state_is_terminal(self, task_id, dim, value) -> None:
        task, obs, act, nxt = _draw(task_id, (2,), 0)
        nxt = nxt.clone()
        nxt[1, dim % task.obs_dim] = value
        done = task.termination(obs, act, nxt)
        assert bool(done[1])


def test_hopper_nan_x_is_terminal() -> None:
    # Issue 16 item 7: Hopper's health check skips x, so a NaN x said "not terminated".
    task = get_task("Hopper-v5")
    obs = np.zeros(12, dtype=np.float32)
    obs[1] = 1.25
    nxt = obs.copy()
    nxt[0] = np.nan
    assert bool(task.termination(obs, np.zeros(3), nxt))
    assert not bool(task.termination(obs, np.zeros(3), obs))


def test_wrong_reward_fn_shape_is_named() -> None:
    from torchrl_mbrl.envs import Task

    task = Task("Toy-v0", 2, 1, reward_fn=lambda o, a, n: n[..., :1])
    with pytest.raises(ValueError, match=r"reward_fn returned \(4, 1\).*batch shape \(4,\)"):
        task.reward(torch.zeros(4, 2), torch.zeros(4, 1), torch.zeros(4, 2))
