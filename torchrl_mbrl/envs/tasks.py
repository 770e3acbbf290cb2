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

__all__ = [
    "Task",
    "find_task",
    "get_task",
    "list_tasks",
    "register_task",
    "task_for_observation",
]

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
        standard_obs_dims (tuple of int, optional): where ``make_kwargs`` add dimensions to
            the env's standard observation (what ``gymnasium.make(env_id)`` returns), the
            indices of this task's observation that form the standard one, in order.
            ``None``: the two are the same. The added dims must be ones the termination does
            not read (the root ``x`` of the locomotion tasks): :meth:`standard_view` fills
            them with zeros.
        observation (str): which observation ``obs`` is: ``"make_env"`` (the one
            :func:`make_env` returns), or ``"standard"`` for a :meth:`standard_view`.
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
    standard_obs_dims: tuple[int, ...] | None = None
    observation: str = "make_env"

    # --- the standard observation ------------------------------------------------------
    @property
    def standard_obs_dim(self) -> int:
        """Size of the env's standard observation (``gymnasium.make(env_id)``'s)."""
        return self.obs_dim if self.standard_obs_dims is None else len(self.standard_obs_dims)

    def standard_view(self) -> Task:
        """This task over the env's standard observation (``gymnasium.make(env_id)``'s).

        Returns ``self`` where the two observations are the same. Otherwise a :class:`Task`
        with ``obs_dim = standard_obs_dim``, ``observation="standard"``, no ``make_kwargs``,
        the angle and model-input-excluded dims renumbered, and the termination evaluated on
        the standard observation with the added dims set to zero (they are ones the
        termination does not read). Its reward raises: the known reward needs what the
        standard observation lacks (e.g. HalfCheetah's forward reward needs the root ``x``).
        An agent that learns the reward (MBPO) needs only the termination.

        Examples:
            >>> from torchrl_mbrl.envs import get_task
            >>> view = get_task("Hopper-v5").standard_view()
            >>> view.obs_dim, view.observation, dict(view.make_kwargs)
            (11, 'standard', {})
        """
        dims = self.standard_obs_dims
        if dims is None:
            return self
        index = {d: i for i, d in enumerate(dims)}
        dropped = tuple(d for d in range(self.obs_dim) if d not in index)
        termination = (
            None if self.termination_fn is None
            else _OnStandardObservation(self.termination_fn, dims, self.obs_dim)
        )
        return Task(
            self.env_id,
            obs_dim=len(dims),
            action_dim=self.action_dim,
            reward_fn=_RewardNeedsDims(self.env_id, dropped),
            termination_fn=termination,
            angle_dims=tuple(index[d] for d in self.angle_dims if d in index),
            model_input_exclude_dims=tuple(
                index[d] for d in self.model_input_exclude_dims if d in index
            ),
            make_kwargs={},
            notes=f"{self.env_id} over gymnasium's standard observation (dims {list(dims)} "
            f"of the make_env observation); the known reward needs dims {list(dropped)}.",
            max_episode_steps=self.max_episode_steps,
            observation="standard",
        )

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


class _OnStandardObservation:
    """A ``(obs, action, next_obs)`` function of the make_env observation, evaluated on the
    standard one: the standard dims scattered into ``[..., obs_dim]``, the others zero."""

    def __init__(self, fn: RewardFn, dims: tuple[int, ...], obs_dim: int) -> None:
        self.fn, self.dims, self.obs_dim = fn, tuple(dims), int(obs_dim)

    def _lift(self, obs: torch.Tensor) -> torch.Tensor:
        full = obs.new_zeros(*obs.shape[:-1], self.obs_dim)
        full[..., list(self.dims)] = obs
        return full

    def __call__(
        self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
    ) -> torch.Tensor:
        return self.fn(self._lift(obs), action, self._lift(next_obs))


class _RewardNeedsDims:
    """The reward of a :meth:`Task.standard_view`: refused, naming the missing dims."""

    def __init__(self, env_id: str, dropped: tuple[int, ...]) -> None:
        self.env_id, self.dropped = env_id, tuple(dropped)

    def __call__(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> Any:
        raise ValueError(
            f"{self.env_id}'s known reward needs dims {list(self.dropped)} of the "
            "observation torchrl_mbrl.envs.make_env returns, which gymnasium's standard "
            f"observation drops: use get_task({self.env_id!r}) on make_env's observations "
            "(or learn the reward)."
        )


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


def task_for_observation(env_id: str, obs_dim: int) -> Task | None:
    """The registered Task of ``env_id`` for an observation of ``obs_dim`` dims, or ``None``.

    The registered :class:`Task` where ``obs_dim`` is its (:func:`make_env`) observation's,
    its :meth:`Task.standard_view` where ``obs_dim`` is the standard observation's
    (``gymnasium.make(env_id)``), ``None`` for an unknown id.

    Raises:
        ValueError: for a registered id and an ``obs_dim`` that fits neither observation.

    Examples:
        >>> task_for_observation("HalfCheetah-v5", 17).observation
        'standard'
        >>> task_for_observation("HalfCheetah-v5", 18).observation
        'make_env'
    """
    task = find_task(env_id)
    if task is None:
        return None
    if int(obs_dim) == task.obs_dim:
        return task
    if int(obs_dim) == task.standard_obs_dim:
        return task.standard_view()
    sizes = sorted({task.obs_dim, task.standard_obs_dim})
    raise ValueError(
        f"the registered Task of {env_id} expects {' or '.join(map(str, sizes))} observation "
        f"dims, the env has {int(obs_dim)}. Build the env with gymnasium.make({env_id!r}) or "
        f"torchrl_mbrl.envs.make_env({env_id!r})."
    )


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
