"""Task registry: known reward, termination and model-input preprocessing per env id.

A :class:`Task` holds what an algorithm needs to know about an environment beyond its
dynamics: the reward and ``terminated`` flag as batched torch functions of
``(obs, action, next_obs)`` (PETS plans with them, MBPO ends its model branches with them,
PILCO derives its cost from them), which observation dimensions are angles, and, for goal
environments, where the goal slices sit in the flat observation that
:func:`~torchrl_mbrl.envs.make_env` returns.

Every registered reward/termination reproduces the environment's own on real transitions;
``tests/envs/test_tasks_mujoco.py`` and ``tests/envs/test_tasks_robotics.py`` check this
for each id.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from typing import Any

import torch

__all__ = ["Task", "find_task", "get_task", "list_tasks", "register_task"]

RewardFn = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


@dataclasses.dataclass
class Task:
    """What an algorithm knows about an environment without learning it.

    Observations are the ones :func:`~torchrl_mbrl.envs.make_env` returns (goal dicts
    already flattened to ``[observation, achieved_goal, desired_goal]``), actions are in
    the environment's own units (not rescaled to ``[-1, 1]``).

    Args:
        env_id (str): the gymnasium id this task describes.
        obs_dim (int): size of the (flat) observation.
        action_dim (int): size of the action.
        reward_fn (Callable): ``(obs [..., obs_dim], action [..., action_dim],
            next_obs [..., obs_dim]) -> reward [...]``.

    Keyword Args:
        termination_fn (Callable, optional): same signature, returns a bool tensor ``[...]``.
            ``None`` means the task never terminates (only truncation by time limit).
        angle_dims (tuple of int): observation indices that are raw angles; model inputs
            replace each by its ``(sin, cos)`` pair (see :meth:`obs_preprocess`).
        model_input_exclude_dims (tuple of int): observation indices that the reward needs
            but a dynamics model should not see as input (e.g. the absolute x position of
            HalfCheetah/Hopper/Walker2d, which the dynamics do not depend on); dropped by
            :meth:`obs_preprocess`. The model still predicts them (as deltas).
        goal_slices (Mapping[str, slice], optional): for goal envs, the slices of
            ``"observation"``, ``"achieved_goal"`` and ``"desired_goal"`` in the flat obs.
        make_kwargs (Mapping): keyword arguments that :func:`make_env` passes to
            ``gymnasium.make`` so that the observation carries what the reward needs
            (e.g. ``exclude_current_positions_from_observation=False`` for HalfCheetah).
        notes (str): what the task changes about the env's default observation, if anything.
        max_episode_steps (int, optional): the env's time limit, for reference.
    """

    env_id: str
    obs_dim: int
    action_dim: int
    reward_fn: RewardFn
    termination_fn: RewardFn | None = None
    angle_dims: tuple[int, ...] = ()
    model_input_exclude_dims: tuple[int, ...] = ()
    goal_slices: Mapping[str, slice] | None = None
    make_kwargs: Mapping[str, Any] = dataclasses.field(default_factory=dict)
    notes: str = ""
    max_episode_steps: int | None = None

    # --- batched functions -------------------------------------------------------------
    def _prepare(
        self, obs: Any, action: Any, next_obs: Any
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Size]:
        # Tensors (numpy arrays and lists converted; integer inputs as float32) broadcast to
        # one leading batch shape, or a ValueError naming what to change.
        def as_tensor(x: Any) -> torch.Tensor:
            t = torch.as_tensor(x)
            return t if t.is_floating_point() else t.to(torch.float32)

        obs, action, next_obs = as_tensor(obs), as_tensor(action), as_tensor(next_obs)
        for name, t, dim in (("obs", obs, self.obs_dim), ("action", action, self.action_dim),
                             ("next_obs", next_obs, self.obs_dim)):
            if t.dim() == 0 or t.shape[-1] != dim:
                raise ValueError(
                    f"{self.env_id}: {name} needs a last dim of {dim}, got shape "
                    f"{tuple(t.shape)}"
                    + (f" (a 0-d value: pass it as shape [..., {dim}])" if t.dim() == 0 else "")
                    + ". Use the observations returned by torchrl_mbrl.envs.make_env (goal "
                    "dicts flattened) and actions of the env's action shape."
                )
        try:
            batch = torch.broadcast_shapes(obs.shape[:-1], action.shape[:-1], next_obs.shape[:-1])
        except RuntimeError:
            raise ValueError(
                f"{self.env_id}: obs {tuple(obs.shape)}, action {tuple(action.shape)} and "
                f"next_obs {tuple(next_obs.shape)} have leading dims that do not broadcast; "
                "give them the same batch shape (expand the action to the particles first)."
            ) from None
        dtype = torch.promote_types(obs.dtype, next_obs.dtype)
        obs = obs.to(dtype).expand(*batch, self.obs_dim)
        next_obs = next_obs.to(dtype).expand(*batch, self.obs_dim)
        action = action.to(device=obs.device).expand(*batch, self.action_dim)
        return obs, action, next_obs, batch

    def reward(self, obs: Any, action: Any, next_obs: Any) -> torch.Tensor:
        """Reward of the transitions, shape ``[...]``: the broadcast leading dims of the inputs.

        Inputs may be tensors, numpy arrays or nested lists; leading dims broadcast (one
        action for many particles, say), a 0-d or wrong-sized last dim is refused.
        """
        obs, action, next_obs, batch = self._prepare(obs, action, next_obs)
        out = self.reward_fn(obs, action, next_obs)
        self._check_output(
            "reward_fn", out, batch,
            "one reward per transition (shape [...], e.g. reduce the last dim with .sum(-1) or "
            "drop a trailing [..., 1])",
        )
        return out

    def termination(self, obs: Any, action: Any, next_obs: Any) -> torch.Tensor:
        """The env's ``terminated`` flag for the transitions, bool ``[...]``.

        A next state with a NaN/inf entry is always terminal (a model rollout that diverged
        must not continue), whatever ``termination_fn`` says; real transitions are finite,
        so this never changes a real flag.
        """
        obs, action, next_obs, batch = self._prepare(obs, action, next_obs)
        diverged = ~torch.isfinite(next_obs).all(dim=-1)
        if self.termination_fn is None:
            return diverged
        out = self.termination_fn(obs, action, next_obs)
        self._check_output("termination_fn", out, batch, "one flag per transition (shape [...])")
        return out.to(torch.bool) | diverged

    def _check_output(self, name: str, out: Any, batch: torch.Size, expected: str) -> None:
        if not isinstance(out, torch.Tensor) or out.shape != batch:
            shape = tuple(out.shape) if isinstance(out, torch.Tensor) else type(out).__name__
            raise ValueError(
                f"{self.env_id}: {name} returned {shape} for inputs with batch shape "
                f"{tuple(batch)}; it must return {expected}."
            )

    # --- model-input preprocessing -----------------------------------------------------
    @property
    def preprocessed_obs_dim(self) -> int:
        """Size of :meth:`obs_preprocess` output."""
        return self.obs_dim + len(self.angle_dims) - len(self.model_input_exclude_dims)

    def obs_preprocess(self, obs: torch.Tensor) -> torch.Tensor:
        """Model-input form of ``obs`` ``[..., obs_dim]`` -> ``[..., preprocessed_obs_dim]``.

        Dims in ``model_input_exclude_dims`` are dropped; angle dimensions are replaced by
        their ``sin`` and ``cos`` (the other dims keep their order, then ``sin`` of each
        angle, then ``cos`` of each angle).
        """
        if not self.angle_dims and not self.model_input_exclude_dims:
            return obs
        skip = set(self.angle_dims) | set(self.model_input_exclude_dims)
        keep = [i for i in range(obs.shape[-1]) if i not in skip]
        if not self.angle_dims:
            return obs[..., keep]
        angles = obs[..., list(self.angle_dims)]
        return torch.cat([obs[..., keep], torch.sin(angles), torch.cos(angles)], dim=-1)


_REGISTRY: dict[str, Task] = {}


def register_task(env_id: str, task: Task, *, overwrite: bool = False) -> Task:
    """Register ``task`` for ``env_id`` so that :func:`get_task` (and PETS/MBPO/PILCO) find it.

    Raises:
        ValueError: if ``env_id`` is registered already and ``overwrite`` is False.
    """
    if env_id in _REGISTRY and not overwrite:
        raise ValueError(f"a Task for {env_id!r} is registered already; pass overwrite=True.")
    _REGISTRY[env_id] = task
    return task


def get_task(env_id: str) -> Task:
    """The registered :class:`Task` of ``env_id``.

    Raises:
        KeyError: for an unknown id; the message lists the registered ids and how to add one.
    """
    _load_builtin_tasks()
    try:
        return _REGISTRY[env_id]
    except KeyError:
        known = ", ".join(sorted(_REGISTRY))
        raise KeyError(
            f"no Task registered for {env_id!r}. Registered ids: {known}. To use another env, "
            "build a torchrl_mbrl.envs.Task(env_id, obs_dim, action_dim, reward_fn, "
            "termination_fn=...) and call torchrl_mbrl.envs.register_task(env_id, task)."
        ) from None


def find_task(env_id: str) -> Task | None:
    """The registered :class:`Task` of ``env_id``, or ``None`` (where :func:`get_task` raises).

    Examples:
        >>> find_task("Pendulum-v1").env_id
        'Pendulum-v1'
        >>> find_task("NoSuchEnv-v0") is None
        True
    """
    _load_builtin_tasks()
    return _REGISTRY.get(env_id)


def list_tasks() -> list[str]:
    """The registered env ids, sorted."""
    _load_builtin_tasks()
    return sorted(_REGISTRY)


_BUILTINS_LOADED = False


def _load_builtin_tasks() -> None:
    # The built-in tasks live in their own modules, registered on first use.
    global _BUILTINS_LOADED
    if _BUILTINS_LOADED:
        return
    _BUILTINS_LOADED = True
    from torchrl_mbrl.envs import tasks_mujoco, tasks_robotics  # noqa: F401
