"""The MuJoCo/Pendulum Tasks reproduce their env's reward and ``terminated`` on real rollouts."""

from __future__ import annotations

import functools
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_mbrl.envs import get_task, make_env
from torchrl_mbrl.envs.tasks_mujoco import MUJOCO_TASK_IDS

IDS = list(MUJOCO_TASK_IDS)
POLICIES = ["random", "bang", "beyond"]
STEPS = 200
BANG_HOLD = 5
TERMINATING = ["InvertedPendulum-v5", "InvertedDoublePendulum-v5", "Hopper-v5", "Walker2d-v5"]
LOCOMOTION = ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"]
# Torso heights straddling the health bounds (Hopper z > 0.7; Walker2d 0.8 < z < 2.0): the
# "drop" rollouts restart each short episode from one, so the z test is exercised, not only
# the pitch test that ends the other rollouts.
DROP_Z = {"Hopper-v5": ((0.6, 0.8),), "Walker2d-v5": ((0.7, 0.9), (1.9, 2.1))}
DROP_EPISODE = 5

# Reward tolerance for float64 inputs. The MuJoCo envs observe float64 but square the float32
# action in float32 (~1e-7 of the control cost); Pendulum-v1 observes float32 while the env
# costs the float64 state; InvertedDoublePendulum-v5's env evaluates the tip at MuJoCo's last
# RK4 stage, not at the returned state (see tasks_mujoco's docstring), up to ~2e-4 off.
ATOL64 = {env_id: 1e-6 for env_id in IDS} | {
    "Pendulum-v1": 1e-5,
    "InvertedDoublePendulum-v5": 5e-4,
}
# Float32 inputs: rounding x to float32 (~6e-8 relative) and dividing by dt (8 ms for
# Hopper/Walker2d) costs ~1e-5 per metre travelled; the other rewards lose ~1e-6.
ATOL32 = {env_id: 1e-5 for env_id in IDS} | {
    "HalfCheetah-v5": 5e-5,
    "Hopper-v5": 5e-5,
    "Walker2d-v5": 5e-5,
    "InvertedDoublePendulum-v5": 5e-4,
}


def _actions(policy: str, low: np.ndarray, high: np.ndarray, seed: int) -> Iterator[np.ndarray]:
    """Endless actions of ``policy`` inside (or, for ``"beyond"``, outside) ``[low, high]``."""
    rng = np.random.default_rng(seed)
    while True:
        if policy in ("random", "drop"):
            yield rng.uniform(low, high)
        elif policy == "bang":
            # Bounds held for BANG_HOLD steps: drives cart/arm/body hard (the double
            # pendulum's links spin past the observation's +-10 rad/s clip), Hopper/Walker2d fall.
            held = np.where(rng.random(low.shape) < 0.5, low, high)
            for _ in range(BANG_HOLD):
                yield held
        elif policy == "beyond":
            # Out of the action box: the MuJoCo envs clamp the control but charge the raw
            # action, Pendulum clips the torque before its cost.
            yield rng.uniform(1.5 * low, 1.5 * high)
        else:
            raise ValueError(policy)


def _reset(env: gym.Env, policy: str, rng: np.random.Generator) -> np.ndarray:
    """``env.reset()``; for ``"drop"`` then moved to a torso height near a health bound."""
    obs, _ = env.reset()
    if policy != "drop":
        return obs
    # Through the env's own set_state / _get_obs, so the observation stays consistent.
    env_id = env.spec.id
    low, high = DROP_Z[env_id][rng.integers(len(DROP_Z[env_id]))]
    sim = env.unwrapped
    qpos = sim.data.qpos.copy()
    qpos[1] = rng.uniform(low, high)
    sim.set_state(qpos, sim.data.qvel.copy())
    return sim._get_obs()


@functools.cache
def _rollout(env_id: str, policy: str, seed: int = 0) -> dict[str, torch.Tensor]:
    """``STEPS`` real transitions (resetting at episode ends), as float64 CPU tensors."""
    env = make_env(env_id, seed=seed)
    rng = np.random.default_rng(seed + 1)
    low = env.action_space.low.astype(np.float64)
    high = env.action_space.high.astype(np.float64)
    actions = _actions(policy, low, high, seed)
    obs = _reset(env, policy, rng)
    episode_steps = 0
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "next_obs", "reward", "terminated")}
    for _ in range(STEPS):
        action = next(actions).astype(env.action_space.dtype)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, next_obs, reward, terminated)):
            rows[key].append(np.asarray(value, dtype=np.float64))
        obs = next_obs
        episode_steps += 1
        if terminated or truncated or (policy == "drop" and episode_steps == DROP_EPISODE):
            obs = _reset(env, policy, rng)
            episode_steps = 0
    env.close()
    out = {k: torch.as_tensor(np.stack(v), dtype=torch.float64) for k, v in rows.items()}
    out["terminated"] = out["terminated"].bool()
    return out


def _task_outputs(
    env_id: str, data: dict[str, torch.Tensor], dtype: torch.dtype, device: torch.device | str
) -> tuple[torch.Tensor, torch.Tensor]:
    task = get_task(env_id)
    args = [data[k].to(device=device, dtype=dtype) for k in ("obs", "action", "next_obs")]
    return task.reward(*args), task.termination(*args)


def _velocity_clipped(env_id: str, next_obs: torch.Tensor) -> torch.Tensor:
    """Steps where InvertedDoublePendulum's observed link velocities sit at the +-10 clip."""
    if env_id != "InvertedDoublePendulum-v5":
        return torch.zeros(next_obs.shape[:-1], dtype=torch.bool)
    return (next_obs[..., 6:8].abs() >= 10.0).any(dim=-1)


class TestTaskMatchesEnv:
    @pytest.mark.parametrize("policy", POLICIES)
    @pytest.mark.parametrize("env_id", IDS)
    def test_float64(self, env_id: str, policy: str, device: torch.device) -> None:
        data = _rollout(env_id, policy)
        reward, terminated = _task_outputs(env_id, data, torch.float64, device)
        assert reward.shape == (STEPS,) and reward.dtype == torch.float64
        assert reward.device.type == device.type and terminated.device.type == device.type
        assert terminated.dtype == torch.bool
        assert torch.equal(terminated.cpu(), data["terminated"])
        exact = ~_velocity_clipped(env_id, data["next_obs"])
        torch.testing.assert_close(
            reward.cpu()[exact], data["reward"][exact], atol=ATOL64[env_id], rtol=0
        )

    @pytest.mark.parametrize("policy", POLICIES)
    @pytest.mark.parametrize("env_id", IDS)
    def test_float32(self, env_id: str, policy: str, device: torch.device) -> None:
        data = _rollout(env_id, policy)
        reward, terminated = _task_outputs(env_id, data, torch.float32, device)
        assert reward.dtype == torch.float32
        assert torch.equal(terminated.cpu(), data["terminated"])
        exact = ~_velocity_clipped(env_id, data["next_obs"])
        torch.testing.assert_close(
            reward.cpu().double()[exact], data["reward"][exact], atol=ATOL32[env_id], rtol=1e-6
        )

    @pytest.mark.parametrize("env_id", IDS)
    def test_leading_batch_dims(self, env_id: str, device: torch.device) -> None:
        # Two rollouts stacked: [2, T, dim]; also broadcast a single action row over them.
        runs = [_rollout(env_id, "random"), _rollout(env_id, "bang")]
        data = {k: torch.stack([r[k] for r in runs]) for k in runs[0]}
        reward, terminated = _task_outputs(env_id, data, torch.float64, device)
        assert reward.shape == (2, STEPS) and terminated.shape == (2, STEPS)
        assert torch.equal(terminated.cpu(), data["terminated"])
        exact = ~_velocity_clipped(env_id, data["next_obs"])
        torch.testing.assert_close(
            reward.cpu()[exact], data["reward"][exact], atol=ATOL64[env_id], rtol=0
        )


class TestHealthBounds:
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    @pytest.mark.parametrize("env_id", sorted(DROP_Z))
    def test_height_bounds(self, env_id: str, dtype: torch.dtype, device: torch.device) -> None:
        data = _rollout(env_id, "drop")
        reward, terminated = _task_outputs(env_id, data, dtype, device)
        assert torch.equal(terminated.cpu(), data["terminated"])
        atol = (ATOL64 if dtype == torch.float64 else ATOL32)[env_id]
        torch.testing.assert_close(reward.cpu().double(), data["reward"], atol=atol, rtol=1e-6)
        # Terminations here come from the height alone (pitch still healthy), and not all steps end.
        pitch_limit = 0.2 if env_id == "Hopper-v5" else 1.0
        by_height = data["terminated"] & (data["next_obs"][:, 2].abs() < pitch_limit)
        assert int(by_height.sum()) >= 5
        assert int((~data["terminated"]).sum()) >= 0.25 * STEPS


class TestTerminationExercised:
    @pytest.mark.parametrize("env_id", TERMINATING)
    def test_rollouts_hit_termination(self, env_id: str) -> None:
        # Otherwise the termination checks above would pass for a Task that never terminates.
        counts = [int(_rollout(env_id, p)["terminated"].sum()) for p in POLICIES]
        assert min(counts) >= 1, counts

    @pytest.mark.parametrize("env_id", sorted(set(IDS) - set(TERMINATING)))
    def test_never_terminates(self, env_id: str) -> None:
        assert get_task(env_id).termination_fn is None
        assert not any(bool(_rollout(env_id, p)["terminated"].any()) for p in POLICIES)


class TestDocumentedLimits:
    def test_double_pendulum_velocity_clip_is_rare_and_one_sided(self) -> None:
        # The env's velocity penalty sees unclipped link velocities, the observation clips
        # them to +-10: there the Task under-charges (reward >= env reward), never over.
        env_id = "InvertedDoublePendulum-v5"
        data = _rollout(env_id, "bang")
        clipped = _velocity_clipped(env_id, data["next_obs"])
        assert 1 <= int(clipped.sum()) <= 0.1 * STEPS
        reward, _ = _task_outputs(env_id, data, torch.float64, torch.device("cpu"))
        gap = reward[clipped] - data["reward"][clipped]
        assert bool((gap >= -ATOL64[env_id]).all()), gap
        assert not _velocity_clipped(env_id, _rollout(env_id, "random")["next_obs"]).any()

    def test_hopper_velocities_far_from_health_limit(self) -> None:
        # The |qvel| < 100 health check is invisible through the +-10 clipped observation;
        # check that real rollouts stay far below it (termination equality above covers the rest).
        env = make_env("Hopper-v5", seed=0)
        actions = _actions("bang", env.action_space.low, env.action_space.high, seed=0)
        env.reset()
        top = 0.0
        for _ in range(STEPS):
            _, _, terminated, truncated, _ = env.step(next(actions).astype(np.float32))
            top = max(top, float(np.abs(env.unwrapped.data.qvel).max()))
            if terminated or truncated:
                env.reset()
        assert top < 50.0


class TestTaskMetadata:
    @pytest.mark.parametrize("env_id", IDS)
    def test_dims_match_make_env(self, env_id: str) -> None:
        task = get_task(env_id)
        env = make_env(env_id, seed=0)
        assert env.observation_space.shape == (task.obs_dim,)
        assert env.action_space.shape == (task.action_dim,)
        assert env.spec.max_episode_steps == task.max_episode_steps
        assert all(0 <= i < task.obs_dim for i in task.angle_dims)
        assert task.preprocessed_obs_dim == (
            task.obs_dim + len(task.angle_dims) - len(task.model_input_exclude_dims)
        )
        env.close()

    @pytest.mark.parametrize("env_id", LOCOMOTION)
    def test_observation_carries_root_x(self, env_id: str) -> None:
        task = get_task(env_id)
        assert task.make_kwargs == {"exclude_current_positions_from_observation": False}
        assert "exclude_current_positions_from_observation=False" in task.notes
        env = make_env(env_id, seed=0)
        env.reset()
        for _ in range(5):
            obs, *_ = env.step(env.action_space.sample())
        np.testing.assert_array_equal(obs[:3], env.unwrapped.data.qpos[:3])
        env.close()

    @pytest.mark.parametrize(
        ("env_id", "qpos_index"), [("InvertedPendulum-v5", 1), ("HalfCheetah-v5", 2)]
    )
    def test_angle_dims_are_hinge_angles(self, env_id: str, qpos_index: int) -> None:
        task = get_task(env_id)
        env = make_env(env_id, seed=0)
        obs, _ = env.reset()
        (dim,) = task.angle_dims
        assert obs[dim] == env.unwrapped.data.qpos[qpos_index]
        pre = task.obs_preprocess(torch.as_tensor(obs)[None])
        torch.testing.assert_close(pre[0, -1], torch.cos(torch.as_tensor(obs[dim])))
        env.close()


class TestStandardView:
    """The locomotion Tasks over gymnasium's standard observation (root x dropped)."""

    @pytest.mark.parametrize("env_id", LOCOMOTION)
    def test_standard_observation_is_the_make_env_one_without_x(self, env_id: str) -> None:
        task = get_task(env_id)
        standard, kept = gym.make(env_id), make_env(env_id)
        a, _ = standard.reset(seed=3)
        b, _ = kept.reset(seed=3)
        np.testing.assert_array_equal(a, b[list(task.standard_obs_dims)])
        for _ in range(5):
            action = standard.action_space.sample()
            a = standard.step(action)[0]
            b = kept.step(action)[0]
        np.testing.assert_array_equal(a, b[list(task.standard_obs_dims)])
        assert standard.observation_space.shape == (task.standard_obs_dim,)

    @pytest.mark.parametrize(
        ("env_id", "policy"),
        [(e, p) for e in LOCOMOTION for p in POLICIES] + [(e, "drop") for e in sorted(DROP_Z)],
    )
    def test_termination_matches_env(self, env_id: str, policy: str) -> None:
        data = _rollout(env_id, policy)
        view = get_task(env_id).standard_view()
        dims = list(get_task(env_id).standard_obs_dims)
        obs, next_obs = data["obs"][:, dims], data["next_obs"][:, dims]
        assert view.obs_dim == len(dims) and view.observation == "standard"
        terminated = view.termination(obs, data["action"], next_obs)
        assert torch.equal(terminated, data["terminated"])

    def test_renumbered_dims_and_refused_reward(self) -> None:
        view = get_task("HalfCheetah-v5").standard_view()
        assert view.angle_dims == (1,) and view.model_input_exclude_dims == ()
        assert dict(view.make_kwargs) == {}
        env = gym.make("HalfCheetah-v5")
        obs, _ = env.reset(seed=0)
        assert obs[1] == env.unwrapped.data.qpos[2]  # the root pitch
        zeros = torch.zeros(2, 17)
        with pytest.raises(ValueError, match=r"needs dims \[0\].*make_env"):
            view.reward(zeros, torch.zeros(2, 6), zeros)

    @pytest.mark.parametrize("env_id", sorted(set(IDS) - set(LOCOMOTION)))
    def test_same_observation_is_the_task_itself(self, env_id: str) -> None:
        task = get_task(env_id)
        assert task.standard_view() is task and task.standard_obs_dim == task.obs_dim
        assert gym.make(env_id).observation_space.shape == (task.obs_dim,)

    def test_task_for_observation(self) -> None:
        from torchrl_mbrl.envs import task_for_observation

        assert task_for_observation("Walker2d-v5", 18) is get_task("Walker2d-v5")
        assert task_for_observation("Walker2d-v5", 17).observation == "standard"
        assert task_for_observation("NoSuchEnv-v0", 3) is None
        with pytest.raises(ValueError, match="17 or 18 observation dims, the env has 5"):
            task_for_observation("Walker2d-v5", 5)
