"""make_env, goal flattening, the Task registry's errors and Task shape/dtype/device handling."""

from __future__ import annotations

import subprocess
import sys

import gymnasium as gym
import gymnasium_robotics
import numpy as np
import pytest
import torch

from torchrl_mbrl.envs import (
    FlattenGoalObservation,
    Task,
    get_task,
    list_tasks,
    make_env,
    register_task,
)
from torchrl_mbrl.envs import tasks as tasks_module

gym.register_envs(gymnasium_robotics)


def transitions(env_id: str, steps: int, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """``(obs, action, next_obs, reward)`` of a random rollout, float64 tensors ``[steps, ...]``."""
    env = make_env(env_id, seed=seed)
    obs, _ = env.reset()
    rows = []
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, next_obs, reward))
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    return tuple(torch.as_tensor(np.asarray(col, dtype=np.float64)) for col in zip(*rows))


class TestMakeEnv:
    def test_fetch_reach_resets_and_steps_flat(self) -> None:
        env = make_env("FetchReach-v4", seed=0)
        assert env.observation_space.shape == (16,)
        obs, info = env.reset()
        assert obs.shape == (16,) and env.observation_space.contains(obs)
        for _ in range(3):
            obs, reward, terminated, _, info = env.step(env.action_space.sample())
            assert obs.shape == (16,) and np.isfinite(obs).all()
            assert reward in (0.0, -1.0) and not terminated and "is_success" in info
        env.close()

    def test_seed_makes_first_reset_reproducible(self) -> None:
        first = [make_env("PointMaze_UMaze-v3", seed=5).reset()[0] for _ in range(2)]
        other = make_env("PointMaze_UMaze-v3", seed=6).reset()[0]
        np.testing.assert_array_equal(first[0], first[1])
        assert not np.array_equal(first[0], other)

    def test_make_kwargs_reach_gymnasium(self) -> None:
        # PointMaze's Task pins the continuing-task defaults; kwargs override them.
        env = make_env("PointMaze_UMaze-v3", seed=0, continuing_task=False)
        assert env.unwrapped.continuing_task is False and env.unwrapped.reset_target is False
        assert make_env("PointMaze_UMaze-v3").unwrapped.continuing_task is True


@pytest.mark.parametrize("env_id", ["FetchPush-v4", "PointMaze_UMazeDense-v3"])
def test_flatten_goal_observation_round_trip(env_id: str) -> None:
    raw = gym.make(env_id)
    flat = FlattenGoalObservation(gym.make(env_id))
    assert flat.goal_slices == dict(get_task(env_id).goal_slices)
    raw_obs, _ = raw.reset(seed=0)
    flat_obs, _ = flat.reset(seed=0)
    raw.action_space.seed(0)
    flats, rewards, parts = [flat_obs], [], [raw_obs]
    for _ in range(20):
        action = raw.action_space.sample()
        raw_obs, raw_reward, *_ = raw.step(action)
        flat_obs, reward, _, _, info = flat.step(action)
        assert reward == raw_reward
        flats.append(flat_obs)
        rewards.append(reward)
        parts.append(raw_obs)
    for flat_obs, raw_obs in zip(flats, parts):
        assert flat_obs.shape == flat.observation_space.shape
        unflat = flat.unflatten(flat_obs)
        assert set(unflat) == set(raw_obs)
        for key in raw_obs:
            np.testing.assert_array_equal(unflat[key], raw_obs[key])
    # The env's own compute_reward on the unflattened parts of the next observations,
    # one by one and batched [T, ...], is the step reward.
    batch = flat.unflatten(np.stack(flats[1:]))
    np.testing.assert_array_equal(
        flat.unwrapped.compute_reward(batch["achieved_goal"], batch["desired_goal"], {}),
        np.asarray(rewards),
    )
    last = flat.unflatten(flats[-1])
    assert (
        flat.unwrapped.compute_reward(last["achieved_goal"], last["desired_goal"], info)
        == (rewards[-1])
    )


def test_flatten_rejects_non_goal_envs() -> None:
    with pytest.raises(ValueError, match="Dict observation space"):
        FlattenGoalObservation(gym.make("mbrl/CartPoleSwingUp-v0"))


class TestRegistry:
    def test_unknown_id_lists_registered_ids_and_how_to_register(self) -> None:
        with pytest.raises(KeyError) as excinfo:
            get_task("NoSuchEnv-v0")
        message = str(excinfo.value)
        assert "NoSuchEnv-v0" in message
        for env_id in ("FetchReach-v4", "PointMaze_UMaze-v3", "mbrl/CartPoleSwingUp-v0"):
            assert env_id in message
        assert "register_task" in message

    def test_builtin_ids_are_listed(self) -> None:
        ids = list_tasks()
        for env_id in (
            "FetchReach-v4",
            "FetchReachDense-v4",
            "FetchPush-v4",
            "FetchPushDense-v4",
            "PointMaze_UMaze-v3",
            "PointMaze_UMazeDense-v3",
            "mbrl/CartPoleSwingUp-v0",
        ):
            assert env_id in ids
        assert ids == sorted(ids)

    def test_register_task_duplicate_and_overwrite(self, monkeypatch: pytest.MonkeyPatch) -> None:
        # Work on a copy of the registry so the built-in tasks are untouched.
        monkeypatch.setattr(tasks_module, "_REGISTRY", dict(tasks_module._REGISTRY))
        first = Task("Toy-v0", 2, 1, lambda o, a, n: n.sum(-1))
        assert register_task("Toy-v0", first) is first
        assert get_task("Toy-v0") is first and "Toy-v0" in list_tasks()
        with pytest.raises(ValueError, match="overwrite=True"):
            register_task("Toy-v0", Task("Toy-v0", 2, 1, lambda o, a, n: n.sum(-1)))
        second = Task("Toy-v0", 2, 1, lambda o, a, n: -n.sum(-1))
        register_task("Toy-v0", second, overwrite=True)
        assert get_task("Toy-v0") is second
        with pytest.raises(ValueError, match="overwrite=True"):
            register_task("FetchReach-v4", second)

    def test_import_registers_swingup_with_gymnasium(self) -> None:
        # A fresh interpreter: the id must come from `import torchrl_mbrl` alone.
        code = (
            "import gymnasium as gym\n"
            "assert 'mbrl/CartPoleSwingUp-v0' not in gym.registry\n"
            "import torchrl_mbrl\n"
            "spec = gym.spec('mbrl/CartPoleSwingUp-v0')\n"
            "assert spec.max_episode_steps == 40, spec\n"
            "env = gym.make('mbrl/CartPoleSwingUp-v0')\n"
            "assert env.reset(seed=0)[0].shape == (4,)\n"
            "print(type(env.unwrapped).__name__)\n"
        )
        out = subprocess.run(
            [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=False
        )
        assert out.returncode == 0, out.stderr
        assert out.stdout.strip() == "CartPoleSwingUpEnv"


@pytest.fixture(scope="module")
def fetch_data() -> tuple[torch.Tensor, ...]:
    return transitions("FetchPushDense-v4", 12)


@pytest.fixture(scope="module")
def swingup_data() -> tuple[torch.Tensor, ...]:
    return transitions("mbrl/CartPoleSwingUp-v0", 12)


class TestTaskFunctions:
    @pytest.mark.parametrize(
        "env_id", ["FetchReach-v4", "PointMaze_UMaze-v3", "mbrl/CartPoleSwingUp-v0"]
    )
    def test_wrong_last_dim_raises(self, env_id: str) -> None:
        task = get_task(env_id)
        obs = torch.zeros(3, task.obs_dim)
        action = torch.zeros(3, task.action_dim)
        with pytest.raises(ValueError, match="make_env"):
            task.reward(obs[..., :-1], action, obs)
        with pytest.raises(ValueError, match="last dim"):
            task.termination(obs, action, torch.zeros(3, task.obs_dim + 1))
        with pytest.raises(ValueError, match="actions"):
            task.reward(obs, torch.zeros(3, task.action_dim + 1), obs)

    @pytest.mark.parametrize("data_name", ["fetch_data", "swingup_data"])
    def test_batch_shapes(self, data_name: str, request: pytest.FixtureRequest) -> None:
        obs, action, next_obs, reward = request.getfixturevalue(data_name)
        task = get_task(
            "FetchPushDense-v4" if data_name == "fetch_data" else "mbrl/CartPoleSwingUp-v0"
        )
        flat = task.reward(obs, action, next_obs)
        assert flat.shape == (12,)
        torch.testing.assert_close(flat, reward, rtol=1e-12, atol=1e-12)
        # [2, T] batches give the same values, laid out as the inputs.
        two = task.reward(obs.view(2, 6, -1), action.view(2, 6, -1), next_obs.view(2, 6, -1))
        assert two.shape == (2, 6)
        torch.testing.assert_close(two.reshape(-1), flat)
        done = task.termination(obs.view(2, 6, -1), action.view(2, 6, -1), next_obs.view(2, 6, -1))
        assert done.shape == (2, 6) and done.dtype == torch.bool and not done.any()
        # A single transition (no batch dims) gives a scalar.
        assert task.reward(obs[0], action[0], next_obs[0]).shape == ()
        assert task.termination(obs[0], action[0], next_obs[0]).shape == ()

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_dtype_and_device(
        self,
        dtype: torch.dtype,
        device: torch.device,
        fetch_data: tuple[torch.Tensor, ...],
        swingup_data: tuple[torch.Tensor, ...],
    ) -> None:
        for env_id, data in (
            ("FetchPushDense-v4", fetch_data),
            ("mbrl/CartPoleSwingUp-v0", swingup_data),
        ):
            task = get_task(env_id)
            obs, action, next_obs, reward = (t.to(device=device, dtype=dtype) for t in data)
            out = task.reward(obs, action, next_obs)
            assert out.dtype == dtype and out.device.type == device.type
            tol = 1e-5 if dtype == torch.float32 else 1e-12
            torch.testing.assert_close(out, reward, rtol=tol, atol=tol)
            done = task.termination(obs, action, next_obs)
            assert done.dtype == torch.bool and done.device.type == device.type

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_sparse_rewards_keep_dtype_and_thresholds(self, dtype: torch.dtype) -> None:
        # Distances just inside / outside each threshold along one axis.
        for env_id, inside, outside, dim in (
            ("FetchReach-v4", 0.0, -1.0, 10),
            ("PointMaze_UMaze-v3", 1.0, 0.0, 4),
        ):
            task = get_task(env_id)
            threshold = 0.05 if env_id.startswith("Fetch") else 0.45
            next_obs = torch.zeros(2, task.obs_dim, dtype=dtype)
            next_obs[0, dim] = threshold * 0.99
            next_obs[1, dim] = threshold * 1.01
            out = task.reward(next_obs, torch.zeros(2, task.action_dim, dtype=dtype), next_obs)
            assert out.dtype == dtype
            assert out.tolist() == [inside, outside]

    def test_swingup_obs_preprocess_uses_sin_cos_of_theta(self) -> None:
        task = get_task("mbrl/CartPoleSwingUp-v0")
        obs = torch.tensor([[0.1, 0.2, 3.0, 0.4]], dtype=torch.float64)
        out = task.obs_preprocess(obs)
        assert task.preprocessed_obs_dim == 5 and out.shape == (1, 5)
        expected = torch.tensor([[0.1, 0.2, 0.4, np.sin(3.0), np.cos(3.0)]], dtype=torch.float64)
        torch.testing.assert_close(out, expected)
