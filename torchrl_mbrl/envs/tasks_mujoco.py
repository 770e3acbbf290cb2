"""Built-in Tasks for the Gymnasium MuJoCo ids (and Pendulum-v1).

Each reward/termination below is the gymnasium 1.4 formula of the env (``*_v5.py``,
``classic_control/pendulum.py``) rewritten as a batched torch function of
``(obs, action, next_obs)`` over the observations :func:`~torchrl_mbrl.envs.make_env`
returns. They hold for the envs' default constructor arguments (weights, ranges,
``frame_skip``); passing other ones to :func:`make_env` needs another Task.

What the observations carry:

- ``HalfCheetah-v5``, ``Hopper-v5``, ``Walker2d-v5``: the forward reward is
  ``(x_after - x_before) / dt``, and the default observation drops ``x``, so these Tasks set
  ``exclude_current_positions_from_observation=False``; ``obs[..., 0]`` is then the root
  ``x`` and every other index moves up by one against the gymnasium docs. Their
  :meth:`~torchrl_mbrl.envs.Task.standard_view` is the task over gymnasium's standard
  observation (``x`` dropped): its termination holds, its reward cannot be computed. MBPO,
  which learns the reward, uses it, so that its policy sees what SB3's SAC sees.
- ``InvertedDoublePendulum-v5``: the tip height/offset is forward kinematics of the cart
  ``x`` and the link angles' ``sin``/``cos``, all in the default observation. Two things
  keep this Task from matching the env to the last digit, and no constructor argument
  exposes what is missing:

  * the env reads the tip from ``data.site_xpos`` after ``mj_step``. MuJoCo last computed
    it at the final RK4 stage state ``q + h * v_stage3`` of the last substep, not at the
    ``qpos`` the step returns (they differ by O(h^3 * jerk), h = 0.01 s). The Task uses the
    returned state, so its reward differs from the env's by up to ~2e-4 (measured; 7e-5
    under uniform random actions), and ``terminated`` can differ only where the tip height
    lies within ~1e-4 of 1 (never seen in the tests' rollouts);
  * its velocity penalty uses the *unclipped* link velocities while the observation clips
    them to ``[-10, 10]``; on steps where a link spins faster than 10 rad/s the Task
    charges the clipped value (its reward is then higher than the env's). That happens on a
    few percent of steps under bang-bang actions held for several steps, on none under
    uniform random actions.
- ``Hopper-v5``: its health check also asks ``|qvel| < 100`` on the unclipped velocities;
  the observation clips them to ``[-10, 10]``, so the Task cannot see that part of the check.
  It is the z/angle part that ends episodes in practice (joint speeds stay far below 100).
- ``Reacher-v5`` and ``Pusher-v5``: the distances are in the default observation
  (``fingertip - target`` in ``obs[..., 8:10]``, its z part is 0 by construction of the xml;
  the three body positions in ``obs[..., 14:23]``).
- The MuJoCo envs charge the control cost on the action *as given* (MuJoCo clamps the
  control internally), so do the Tasks; Pendulum clips the torque to ``[-2, 2]`` first, as
  the env does.

Angle dims: ``InvertedPendulum-v5`` (hinge, index 1) and ``HalfCheetah-v5`` (root pitch,
index 2 with ``x`` kept; the cheetah can flip over, so the angle can wind past pi). Hopper
and Walker2d root pitch and all range-limited hinge joints stay well inside ``(-pi, pi)``
(the episode ends first), so they stay raw. Pendulum, Reacher and InvertedDoublePendulum
already observe ``cos``/``sin``.

Examples:
    >>> import torch
    >>> from torchrl_mbrl.envs import get_task
    >>> task = get_task("HalfCheetah-v5")
    >>> task.make_kwargs
    {'exclude_current_positions_from_observation': False}
    >>> obs, next_obs = torch.zeros(5, 18), torch.zeros(5, 18)
    >>> next_obs[:, 0] = 0.1  # moved 0.1 m forward in one step (dt = 0.05 s)
    >>> task.reward(obs, torch.zeros(5, 6), next_obs)
    tensor([2., 2., 2., 2., 2.])
"""

from __future__ import annotations

import torch

from torchrl_mbrl.envs.tasks import Task, register_task

__all__ = ["MUJOCO_TASK_IDS"]

_KEEP_X = {"exclude_current_positions_from_observation": False}


def _without_x(obs_dim: int) -> tuple[int, ...]:
    # the standard observation is the make_env one without its root x (index 0)
    return tuple(range(1, obs_dim))


def _sq_sum(action: torch.Tensor) -> torch.Tensor:
    return action.square().sum(dim=-1)


# --- Pendulum-v1 -------------------------------------------------------------------------
# obs = [cos(th), sin(th), thdot] of the state *before* the step, which is what the cost uses.
def _pendulum_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    # atan2 lands in [-pi, pi], the range of gymnasium's angle_normalize (up to the sign of
    # pi, which the square removes).
    theta = torch.atan2(obs[..., 1], obs[..., 0])
    torque = action[..., 0].clamp(-2.0, 2.0)
    cost = theta.square() + 0.1 * obs[..., 2].square() + 0.001 * torque.square()
    return -cost


# --- InvertedPendulum-v5 -----------------------------------------------------------------
# obs = [cart x, hinge angle, cart v, hinge angular velocity]
def _inverted_pendulum_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    return ~torch.isfinite(next_obs).all(dim=-1) | (next_obs[..., 1].abs() > 0.2)


def _inverted_pendulum_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    alive = ~_inverted_pendulum_termination(obs, action, next_obs)
    return alive.to(torch.promote_types(next_obs.dtype, torch.float32))


# --- InvertedDoublePendulum-v5 -----------------------------------------------------------
# obs = [cart x, sin th1, sin th2, cos th1, cos th2, qvel (3, clipped to +-10), constraint force]
# Both links are 0.6 m long, hinged at the cart's origin; th2 is relative to link 1.
_IDP_LINK = 0.6


def _idp_tip(next_obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    s1, s2, c1, c2 = (next_obs[..., i] for i in range(1, 5))
    sin12 = s1 * c2 + c1 * s2  # sin(th1 + th2)
    cos12 = c1 * c2 - s1 * s2
    x = next_obs[..., 0] + _IDP_LINK * (s1 + sin12)
    y = _IDP_LINK * (c1 + cos12)
    return x, y


def _idp_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    return _idp_tip(next_obs)[1] <= 1.0


def _idp_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    x, y = _idp_tip(next_obs)
    alive = (y > 1.0).to(y.dtype)
    dist_penalty = 0.01 * x.square() + (y - 2.0).square()
    vel_penalty = 1e-3 * next_obs[..., 6].square() + 5e-3 * next_obs[..., 7].square()
    return 10.0 * alive - dist_penalty - vel_penalty


# --- Reacher-v5 --------------------------------------------------------------------------
# obs[..., 8:10] = (fingertip - target)[:2]; both bodies sit at z = 0.01, so that is the whole
# distance vector.
def _reacher_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    dist = torch.linalg.vector_norm(next_obs[..., 8:10], dim=-1)
    return -dist - _sq_sum(action)


# --- Pusher-v5 ---------------------------------------------------------------------------
# obs[..., 14:17] tips_arm, [17:20] object, [20:23] goal (body centres of mass).
def _pusher_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    tips, obj, goal = next_obs[..., 14:17], next_obs[..., 17:20], next_obs[..., 20:23]
    near = torch.linalg.vector_norm(obj - tips, dim=-1)
    dist = torch.linalg.vector_norm(obj - goal, dim=-1)
    return -dist - 0.1 * _sq_sum(action) - 0.5 * near


# --- HalfCheetah-v5, Hopper-v5, Walker2d-v5 (x kept in obs[..., 0]) -------------------------
# dt = xml timestep * frame_skip: HalfCheetah 0.01 * 5, Hopper and Walker2d 0.002 * 4.
_HALF_CHEETAH_DT = 0.05
_HOPPER_DT = 0.008
_WALKER2D_DT = 0.008


def _half_cheetah_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    forward = (next_obs[..., 0] - obs[..., 0]) / _HALF_CHEETAH_DT
    return forward - 0.1 * _sq_sum(action)


def _hopper_healthy(next_obs: torch.Tensor) -> torch.Tensor:
    # obs = [x, z, pitch, 3 joints, 6 qvel]; gymnasium checks state_vector()[2:] = obs[2:]
    # (with unclipped velocities, see the module docstring), z in (0.7, inf), pitch in (-0.2, 0.2).
    z, pitch = next_obs[..., 1], next_obs[..., 2]
    state = next_obs[..., 2:]
    healthy_state = ((state > -100.0) & (state < 100.0)).all(dim=-1)
    return healthy_state & (z > 0.7) & (z < float("inf")) & (pitch > -0.2) & (pitch < 0.2)


def _hopper_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    return ~_hopper_healthy(next_obs)


def _hopper_reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
    forward = (next_obs[..., 0] - obs[..., 0]) / _HOPPER_DT
    healthy = _hopper_healthy(next_obs).to(forward.dtype)
    return forward + healthy - 1e-3 * _sq_sum(action)


def _walker2d_healthy(next_obs: torch.Tensor) -> torch.Tensor:
    # obs = [x, z, pitch, 6 joints, 9 qvel]; z in (0.8, 2.0), pitch in (-1, 1).
    z, pitch = next_obs[..., 1], next_obs[..., 2]
    return (z > 0.8) & (z < 2.0) & (pitch > -1.0) & (pitch < 1.0)


def _walker2d_termination(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    return ~_walker2d_healthy(next_obs)


def _walker2d_reward(
    obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
) -> torch.Tensor:
    forward = (next_obs[..., 0] - obs[..., 0]) / _WALKER2D_DT
    healthy = _walker2d_healthy(next_obs).to(forward.dtype)
    return forward + healthy - 1e-3 * _sq_sum(action)


_TASKS = [
    Task(
        "Pendulum-v1",
        obs_dim=3,
        action_dim=1,
        reward_fn=_pendulum_reward,
        notes="obs is [cos th, sin th, thdot] already; reward uses the pre-step state of obs "
        "and the torque clipped to [-2, 2], as the env does.",
        max_episode_steps=200,
    ),
    Task(
        "InvertedPendulum-v5",
        obs_dim=4,
        action_dim=1,
        reward_fn=_inverted_pendulum_reward,
        termination_fn=_inverted_pendulum_termination,
        angle_dims=(1,),
        notes="default observation; reward 1 while |hinge angle| <= 0.2 (next_obs).",
        max_episode_steps=1000,
    ),
    Task(
        "InvertedDoublePendulum-v5",
        obs_dim=9,
        action_dim=1,
        reward_fn=_idp_reward,
        termination_fn=_idp_termination,
        notes="default observation; tip position by forward kinematics (links 0.6 m) of the "
        "returned state, while the env reads MuJoCo's tip from its last RK4 stage: rewards "
        "agree to ~2e-4, not exactly. The velocity penalty sees the observation's velocities, "
        "clipped to [-10, 10]; the env uses unclipped ones, so where a link spins faster than "
        "10 rad/s the Task reward is higher than the env's (no env argument exposes either).",
        max_episode_steps=1000,
    ),
    Task(
        "Reacher-v5",
        obs_dim=10,
        action_dim=2,
        reward_fn=_reacher_reward,
        notes="default observation; obs[8:10] is fingertip - target (z part is 0).",
        max_episode_steps=50,
    ),
    Task(
        "Pusher-v5",
        obs_dim=23,
        action_dim=7,
        reward_fn=_pusher_reward,
        notes="default observation; obs[14:17] tips_arm, [17:20] object, [20:23] goal. The "
        "arm's hinge joints are range-limited inside (-pi, pi), so none is an angle dim.",
        max_episode_steps=100,
    ),
    Task(
        "HalfCheetah-v5",
        obs_dim=18,
        action_dim=6,
        reward_fn=_half_cheetah_reward,
        angle_dims=(2,),
        make_kwargs=dict(_KEEP_X),
        model_input_exclude_dims=(0,),
        standard_obs_dims=_without_x(18),
        notes="make_env keeps the root x (exclude_current_positions_from_observation=False): "
        "obs[0] is x, obs[1] z, obs[2] the root pitch (an angle dim: the cheetah can flip).",
        max_episode_steps=1000,
    ),
    Task(
        "Hopper-v5",
        obs_dim=12,
        action_dim=3,
        reward_fn=_hopper_reward,
        termination_fn=_hopper_termination,
        make_kwargs=dict(_KEEP_X),
        model_input_exclude_dims=(0,),
        standard_obs_dims=_without_x(12),
        notes="make_env keeps the root x (exclude_current_positions_from_observation=False): "
        "obs[0] is x, obs[1] z, obs[2] pitch. The env's |qvel| < 100 health check uses "
        "unclipped velocities the observation clips to [-10, 10]; the Task checks the "
        "observed ones. No angle dims: pitch and joints never wrap before termination.",
        max_episode_steps=1000,
    ),
    Task(
        "Walker2d-v5",
        obs_dim=18,
        action_dim=6,
        reward_fn=_walker2d_reward,
        termination_fn=_walker2d_termination,
        make_kwargs=dict(_KEEP_X),
        model_input_exclude_dims=(0,),
        standard_obs_dims=_without_x(18),
        notes="make_env keeps the root x (exclude_current_positions_from_observation=False): "
        "obs[0] is x, obs[1] z, obs[2] pitch. No angle dims: pitch and joints never wrap "
        "before termination.",
        max_episode_steps=1000,
    ),
]

MUJOCO_TASK_IDS: tuple[str, ...] = tuple(task.env_id for task in _TASKS)

for _task in _TASKS:
    register_task(_task.env_id, _task)
del _task
