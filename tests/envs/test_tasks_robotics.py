"""The robotics and swing-up Tasks reproduce their envs' rewards and terminations exactly.

Every transition of random, scripted and perturbed-scripted rollouts through ``make_env`` is
checked, all transitions of a rollout in one batched Task call. The scripted policies reach
the goal, so the success branches of the sparse rewards (Fetch 0, PointMaze 1) are hit.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_mbrl.envs import FlattenGoalObservation, get_task, make_env

FETCH_IDS = ["FetchReach-v4", "FetchReachDense-v4", "FetchPush-v4", "FetchPushDense-v4"]
MAZE_IDS = ["PointMaze_UMaze-v3", "PointMaze_UMazeDense-v3"]
SWINGUP_ID = "mbrl/CartPoleSwingUp-v0"
ALL_IDS = [*FETCH_IDS, *MAZE_IDS, SWINGUP_ID]

Policy = Callable[[gym.Env, np.ndarray, np.random.Generator], np.ndarray]


# --- scripted policies (they read the flat observations make_env returns) --------------------
def fetch_reach_policy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Move the gripper ``obs[0:3]`` straight to the goal ``obs[13:16]``."""
    action = np.zeros(4, dtype=np.float32)
    action[:3] = np.clip(10.0 * (obs[13:16] - obs[0:3]), -1.0, 1.0)
    return action


def fetch_push_policy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Get behind the block (above it, so as not to knock it), then push it to the goal."""
    grip, block, goal = obs[0:3], obs[3:6], obs[28:31]
    to_goal = goal[:2] - block[:2]
    remaining = np.linalg.norm(to_goal)
    u = to_goal / max(remaining, 1e-6)
    pre_push = block[:2] - 0.06 * u
    rel = grip[:2] - block[:2]
    along = rel @ u
    behind = along < -0.035 and np.linalg.norm(rel - along * u) < 0.015
    if remaining < 0.01:
        target = grip.copy()
    elif behind and grip[2] < block[2] + 0.02:
        target = np.array([*(goal[:2] - 0.05 * u), block[2]])
    elif np.linalg.norm(grip[:2] - pre_push) > 0.015:
        lifted = grip[2] > block[2] + 0.06
        target = np.array([*(pre_push if lifted else grip[:2]), block[2] + 0.1])
    else:
        target = np.array([*pre_push, block[2]])
    action = np.zeros(4, dtype=np.float32)
    action[:3] = np.clip(10.0 * (target - grip), -1.0, 1.0)
    return action


def maze_policy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """PD control towards the next cell centre on a BFS path through the maze, then the goal."""
    maze = env.unwrapped.maze
    pos, vel, goal = obs[0:2], obs[2:4], obs[6:8]
    start = tuple(int(i) for i in maze.cell_xy_to_rowcol(pos))
    end = tuple(int(i) for i in maze.cell_xy_to_rowcol(goal))
    parent: dict[tuple[int, int], tuple[int, int] | None] = {start: None}
    queue = deque([start])
    while queue:
        cell = queue.popleft()
        if cell == end:
            break
        for di, dj in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            nxt = (cell[0] + di, cell[1] + dj)
            if nxt not in parent and maze.maze_map[nxt[0]][nxt[1]] != 1:
                parent[nxt] = cell
                queue.append(nxt)
    path = [end]
    while path[-1] != start:
        path.append(parent[path[-1]])
    waypoint = goal if len(path) == 1 else maze.cell_rowcol_to_xy(np.array(path[-2]))
    return np.clip(5.0 * (waypoint - pos) - 1.0 * vel, -1.0, 1.0).astype(np.float32)


def swingup_policy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Energy pumping towards the upright energy, with the cart pulled back to the origin."""
    x, x_dot, theta, theta_dot = obs
    upright_energy = 0.5 * 0.5 * 9.82 * 0.5
    pump = np.clip(upright_energy - env.unwrapped.energy(obs), -1.0, 1.0)
    force = -10.0 * pump * (np.sign(theta_dot * np.cos(theta)) or 1.0) - 5.0 * x - x_dot
    return np.clip([force], -10.0, 10.0).astype(np.float32)


def random_policy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return env.action_space.sample()


def perturbed(policy: Policy, scale: float) -> Policy:
    """``policy`` plus Gaussian noise of ``scale`` times the action range, clipped."""

    def noisy(env: gym.Env, obs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        space = env.action_space
        action = policy(env, obs, rng) + scale * (space.high - space.low) * rng.standard_normal(
            space.shape
        )
        return np.clip(action, space.low, space.high).astype(space.dtype)

    return noisy


SCRIPTED: dict[str, Policy] = {
    **{i: fetch_reach_policy for i in FETCH_IDS if i.startswith("FetchReach")},
    **{i: fetch_push_policy for i in FETCH_IDS if i.startswith("FetchPush")},
    **dict.fromkeys(MAZE_IDS, maze_policy),
    SWINGUP_ID: swingup_policy,
}
EPISODE_STEPS = {**dict.fromkeys(FETCH_IDS, 50), **dict.fromkeys(MAZE_IDS, 300), SWINGUP_ID: 40}


def rollout(env_id: str, policy: Policy, steps: int, seed: int) -> dict[str, torch.Tensor]:
    """``steps`` transitions of ``policy`` in ``make_env(env_id, seed=seed)``, resetting on done."""
    env = make_env(env_id, seed=seed)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset()
    rows: dict[str, list] = {k: [] for k in ("obs", "action", "next_obs", "reward", "terminated")}
    for _ in range(steps):
        action = policy(env, obs, rng)
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for key, value in zip(rows, (obs, action, next_obs, reward, terminated)):
            rows[key].append(value)
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    out = {k: torch.as_tensor(np.asarray(v, dtype=np.float64)) for k, v in rows.items()}
    out["terminated"] = out["terminated"].bool()
    return out


def assert_task_reproduces(env_id: str, data: dict[str, torch.Tensor]) -> None:
    task = get_task(env_id)
    # One batched call over the whole rollout.
    reward = task.reward(data["obs"], data["action"], data["next_obs"])
    terminated = task.termination(data["obs"], data["action"], data["next_obs"])
    assert reward.shape == data["reward"].shape and reward.dtype == torch.float64
    torch.testing.assert_close(reward, data["reward"], rtol=1e-12, atol=1e-12)
    assert terminated.dtype == torch.bool
    assert torch.equal(terminated, data["terminated"])


@pytest.mark.parametrize("env_id", ALL_IDS)
class TestTaskMatchesEnv:
    def test_metadata_matches_env(self, env_id: str) -> None:
        task = get_task(env_id)
        env = make_env(env_id, seed=0)
        assert env.observation_space.shape == (task.obs_dim,)
        assert env.action_space.shape == (task.action_dim,)
        assert env.spec.max_episode_steps == task.max_episode_steps == EPISODE_STEPS[env_id]
        wrapper = env
        while not isinstance(wrapper, FlattenGoalObservation) and isinstance(wrapper, gym.Wrapper):
            wrapper = wrapper.env
        if env_id == SWINGUP_ID:
            assert not isinstance(wrapper, FlattenGoalObservation)
            assert task.goal_slices is None and task.angle_dims == (2,)
        else:
            assert isinstance(wrapper, FlattenGoalObservation)
            assert dict(task.goal_slices) == wrapper.goal_slices
            assert task.angle_dims == ()
        env.close()

    def test_random_rollout(self, env_id: str) -> None:
        # Longer than one episode for the short-episode envs, so a reset is crossed.
        steps = {SWINGUP_ID: 80, **dict.fromkeys(FETCH_IDS, 60)}.get(env_id, 150)
        assert_task_reproduces(env_id, rollout(env_id, random_policy, steps, seed=1))

    def test_perturbed_policy_rollout(self, env_id: str) -> None:
        policy = perturbed(SCRIPTED[env_id], scale=0.1)
        data = rollout(env_id, policy, EPISODE_STEPS[env_id], seed=2)
        assert_task_reproduces(env_id, data)

    def test_scripted_rollout_reaches_goal(self, env_id: str) -> None:
        data = rollout(env_id, SCRIPTED[env_id], EPISODE_STEPS[env_id], seed=1)
        assert_task_reproduces(env_id, data)
        reward = data["reward"]
        # Both branches of each reward are exercised (success and failure).
        if env_id in ("FetchReach-v4", "FetchPush-v4"):
            assert (reward == 0).any() and (reward == -1).any()
        elif env_id in ("FetchReachDense-v4", "FetchPushDense-v4"):
            assert reward.max() > -0.05 and reward.min() < -0.05
        elif env_id == "PointMaze_UMaze-v3":
            assert (reward == 1).any() and (reward == 0).any()
        elif env_id == "PointMaze_UMazeDense-v3":
            assert reward.max() > np.exp(-0.45) and reward.min() < np.exp(-0.45)
        else:  # energy pumping brings the tip close to upright
            assert reward.max() > 0.5 and reward.min() < 0.01


def test_pointmaze_goal_stays_and_never_terminates() -> None:
    """Under the pinned continuing_task=True, reset_target=False the goal is kept once reached."""
    data = rollout("PointMaze_UMaze-v3", maze_policy, 300, seed=1)
    desired = data["next_obs"][:, 6:8]
    assert (data["reward"] == 1).sum() > 100
    assert torch.equal(desired, desired[:1].expand_as(desired))
    assert not data["terminated"].any()


@pytest.mark.parametrize("env_id", FETCH_IDS + MAZE_IDS)
def test_reward_at_and_around_the_threshold_equals_compute_reward(env_id: str) -> None:
    """Goal distances exactly at, just below and just above the threshold, in float64."""
    env = make_env(env_id)
    task = get_task(env_id)
    slices = task.goal_slices
    goal_dim = slices["achieved_goal"].stop - slices["achieved_goal"].start
    threshold = 0.05 if env_id.startswith("Fetch") else 0.45
    distances = np.array([threshold, np.nextafter(threshold, 0.0), np.nextafter(threshold, 1.0)])
    distances = np.concatenate([distances, np.linspace(0.0, 3 * threshold, 31)])
    rng = np.random.default_rng(0)
    next_obs = rng.normal(size=(len(distances), task.obs_dim))
    # Offset the achieved goal from 0 along one axis, so the distance is exactly `distances`.
    next_obs[:, slices["achieved_goal"]] = next_obs[:, slices["desired_goal"]]
    next_obs[:, slices["desired_goal"].start + 1] = 0.0
    next_obs[:, slices["achieved_goal"].start + 1] = distances
    achieved, desired = next_obs[:, slices["achieved_goal"]], next_obs[:, slices["desired_goal"]]
    expected = np.asarray(env.unwrapped.compute_reward(achieved, desired, {}), dtype=np.float64)
    np.testing.assert_array_equal(np.linalg.norm(achieved - desired, axis=-1), distances)
    assert goal_dim == achieved.shape[-1]
    obs = torch.as_tensor(next_obs)
    reward = task.reward(obs, torch.zeros(len(obs), task.action_dim, dtype=obs.dtype), obs)
    torch.testing.assert_close(reward, torch.as_tensor(expected), rtol=1e-12, atol=1e-12)
    env.close()
