"""Built-in Tasks for Gymnasium-Robotics ids and ``mbrl/CartPoleSwingUp-v0``.

Registered on first use of :func:`~torchrl_mbrl.envs.get_task` (and by
:func:`~torchrl_mbrl.envs.make_env`). The rewards reproduce gymnasium-robotics 1.4.2:

- Fetch (``FetchReach-v4``, ``FetchPush-v4`` and their ``Dense`` variants): with
  ``d = ||achieved_goal - desired_goal||`` of the next observation (the gripper position for
  Reach, the block position for Push), sparse reward ``-(d > 0.05)``, dense reward ``-d``.
  Fetch envs never terminate (50-step time limit).
- ``PointMaze_UMaze-v3`` / ``PointMaze_UMazeDense-v3``: sparse reward ``d <= 0.45`` (as 0/1),
  dense reward ``exp(-d)``. With the defaults pinned in ``make_kwargs``
  (``continuing_task=True``, ``reset_target=False``) the episode never terminates and the goal
  stays put after it is reached (300-step time limit). The env computes the reward against
  the goal *before* any goal update, which is the ``desired_goal`` of the next observation.
- ``mbrl/CartPoleSwingUp-v0``: ``exp(-d^2 / (2 * 0.25^2))`` with ``d`` the pole tip's distance
  from its upright target (see :mod:`torchrl_mbrl.envs.cartpole_swingup`); never terminates.

Goal envs come out of ``make_env`` flattened to ``[observation, achieved_goal,
desired_goal]``; each Task's ``goal_slices`` names the three parts.
"""

from __future__ import annotations

import torch

from torchrl_mbrl.envs.tasks import RewardFn, Task, register_task

__all__ = ["goal_distance", "goal_slices", "maze_goal_reached", "swingup_reward"]

# gymnasium-robotics 1.4.2: fetch/reach.py and fetch/push.py pass distance_threshold=0.05;
# maze/maze_v4.py hard-codes 0.45. Python floats, so float64 inputs compare in float64.
FETCH_DISTANCE_THRESHOLD = 0.05
MAZE_GOAL_RADIUS = 0.45
# CartPoleSwingUpEnv defaults (pole length and reward width, in m).
SWINGUP_POLE_LENGTH = 0.5
SWINGUP_COST_WIDTH = 0.25


def goal_slices(observation_dim: int, goal_dim: int) -> dict[str, slice]:
    """Slices of ``observation``, ``achieved_goal`` and ``desired_goal`` in the flat obs.

    Examples:
        >>> goal_slices(10, 3)["desired_goal"]
        slice(13, 16, None)
    """
    return {
        "observation": slice(0, observation_dim),
        "achieved_goal": slice(observation_dim, observation_dim + goal_dim),
        "desired_goal": slice(observation_dim + goal_dim, observation_dim + 2 * goal_dim),
    }


def goal_distance(obs: torch.Tensor, slices: dict[str, slice]) -> torch.Tensor:
    """``||achieved_goal - desired_goal||`` of flat goal obs ``[..., obs_dim]`` -> ``[...]``.

    Summed in the order ``numpy.linalg.norm(..., axis=-1)`` uses, so float64 inputs give the
    env's distance to the last bit in practice.

    Args:
        obs (Tensor): flat goal observations ``[..., obs_dim]``.
        slices (dict): the Task's ``goal_slices``.

    Examples:
        >>> obs = torch.tensor([[9.0, 0.0, 0.0, 3.0, 4.0]])
        >>> goal_distance(obs, goal_slices(1, 2))
        tensor([5.])
    """
    diff = obs[..., slices["achieved_goal"]] - obs[..., slices["desired_goal"]]
    return (diff * diff).sum(dim=-1).sqrt()


def _fetch_reward(slices: dict[str, slice], dense: bool) -> RewardFn:
    def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        d = goal_distance(next_obs, slices)
        if dense:
            return -d
        return -(d > FETCH_DISTANCE_THRESHOLD).to(next_obs.dtype)

    return reward


def _maze_reward(slices: dict[str, slice], dense: bool) -> RewardFn:
    def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        d = goal_distance(next_obs, slices)
        if dense:
            return torch.exp(-d)
        return (d <= MAZE_GOAL_RADIUS).to(next_obs.dtype)

    return reward


def maze_goal_reached(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    """PointMaze's ``terminated`` under ``continuing_task=False``: ``d <= 0.45``, bool ``[...]``.

    Not used by the registered Tasks (they pin ``continuing_task=True``); register a Task
    with ``termination_fn=maze_goal_reached`` to run the episodic variant.
    """
    return goal_distance(next_obs, goal_slices(4, 2)) <= MAZE_GOAL_RADIUS


def swingup_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    """Swing-up reward ``exp(-d^2 / (2 * 0.25^2))`` of ``next_obs`` ``[..., 4]`` -> ``[...]``.

    ``next_obs`` is ``[x, x_dot, theta, theta_dot]``; ``d`` the tip's distance from ``(0, l)``.
    ``obs`` and ``action`` are unused (the reward depends on the next state only).

    Examples:
        >>> upright, hanging = [0.0, 0.0, torch.pi, 0.0], [0.0, 0.0, 0.0, 0.0]
        >>> next_obs = torch.tensor([upright, hanging], dtype=torch.float64)
        >>> [round(r, 6) for r in swingup_reward(next_obs, torch.zeros(2, 1), next_obs).tolist()]
        [1.0, 0.000335]
    """
    l = SWINGUP_POLE_LENGTH
    x, theta = next_obs[..., 0], next_obs[..., 2]
    d_sq = (x + l * torch.sin(theta)) ** 2 + (l * torch.cos(theta) + l) ** 2
    return torch.exp(-d_sq / (2.0 * SWINGUP_COST_WIDTH**2))


def _register_all() -> None:
    for name, observation_dim in (("FetchReach", 10), ("FetchPush", 25)):
        slices = goal_slices(observation_dim, 3)
        for dense in (False, True):
            env_id = f"{name}{'Dense' if dense else ''}-v4"
            kind = "-d" if dense else "-(d > 0.05)"
            register_task(
                env_id,
                Task(
                    env_id,
                    obs_dim=observation_dim + 6,
                    action_dim=4,
                    reward_fn=_fetch_reward(slices, dense),
                    goal_slices=slices,
                    notes=(
                        f"flat obs [observation ({observation_dim}), achieved_goal (3), "
                        f"desired_goal (3)]; reward {kind}, d = ||achieved - desired|| of "
                        "next_obs; never terminates."
                    ),
                    max_episode_steps=50,
                ),
            )
    slices = goal_slices(4, 2)
    for dense in (False, True):
        env_id = f"PointMaze_UMaze{'Dense' if dense else ''}-v3"
        kind = "exp(-d)" if dense else "float(d <= 0.45)"
        register_task(
            env_id,
            Task(
                env_id,
                obs_dim=8,
                action_dim=2,
                reward_fn=_maze_reward(slices, dense),
                goal_slices=slices,
                make_kwargs={"continuing_task": True, "reset_target": False},
                notes=(
                    "flat obs [x, y, vx, vy, achieved x, y, desired x, y]; reward "
                    f"{kind}, d = ||achieved - desired|| of next_obs. Pins continuing_task=True "
                    "(never terminates; the goal stays after it is reached); with "
                    "continuing_task=False register termination_fn=maze_goal_reached instead."
                ),
                max_episode_steps=300,
            ),
        )
    register_task(
        "mbrl/CartPoleSwingUp-v0",
        Task(
            "mbrl/CartPoleSwingUp-v0",
            obs_dim=4,
            action_dim=1,
            reward_fn=swingup_reward,
            angle_dims=(2,),
            notes=(
                "obs [x, x_dot, theta, theta_dot], theta = 0 hanging down, raw (unwrapped); "
                "reward exp(-d^2 / (2 * 0.25^2)), d = pole tip distance from (0, 0.5) in "
                "next_obs; never terminates."
            ),
            max_episode_steps=40,
        ),
    )


_register_all()
