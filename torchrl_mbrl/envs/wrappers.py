"""Gymnasium wrappers shared by PETS, MBPO and PILCO, and :func:`make_env`."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

__all__ = ["GOAL_KEYS", "FlattenGoalObservation", "SeedOnFirstReset", "make_env"]

#: The keys of a goal env's ``Dict`` observation, in the order :func:`make_env` flattens them.
GOAL_KEYS = ("observation", "achieved_goal", "desired_goal")


class FlattenGoalObservation(gym.ObservationWrapper):
    """Flatten a goal-env ``Dict`` observation to a Box ``[observation, achieved, desired]``.

    The slices of the three parts are in :attr:`goal_slices` (and in the env's
    :class:`~torchrl_mbrl.envs.Task`). :meth:`unflatten` inverts the map, so
    ``env.unwrapped.compute_reward`` can still be called on the parts.

    Args:
        env (gym.Env): an env whose observation space is a ``Dict`` with the keys
            ``"observation"``, ``"achieved_goal"`` and ``"desired_goal"``.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = env.observation_space
        if not isinstance(space, gym.spaces.Dict) or not all(k in space.spaces for k in GOAL_KEYS):
            raise ValueError(
                f"FlattenGoalObservation needs a Dict observation space with keys {GOAL_KEYS}, "
                f"got {space}."
            )
        self.goal_slices: dict[str, slice] = {}
        start = 0
        lows, highs = [], []
        for key in GOAL_KEYS:
            sub = space.spaces[key]
            size = int(np.prod(sub.shape))
            self.goal_slices[key] = slice(start, start + size)
            start += size
            lows.append(np.broadcast_to(sub.low, sub.shape).reshape(-1))
            highs.append(np.broadcast_to(sub.high, sub.shape).reshape(-1))
        dtype = space.spaces["observation"].dtype
        self.observation_space = gym.spaces.Box(
            np.concatenate(lows).astype(dtype), np.concatenate(highs).astype(dtype), dtype=dtype
        )

    def observation(self, observation: dict[str, np.ndarray]) -> np.ndarray:
        return np.concatenate(
            [np.asarray(observation[k]).reshape(-1) for k in GOAL_KEYS]
        ).astype(self.observation_space.dtype, copy=False)

    def unflatten(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """The ``Dict`` observation of a flat one ``[..., obs_dim]``."""
        return {k: flat[..., s] for k, s in self.goal_slices.items()}


class SeedOnFirstReset(gym.Wrapper):
    """Seed the env's first ``reset()`` (and its action and observation spaces) with ``seed``.

    ``gymnasium`` seeds at ``reset(seed=...)``; torchrl and SB3 call ``reset()`` without
    one, so this makes ``make_env(id, seed=s)`` reproducible under either.

    Args:
        env (gym.Env): the env to seed.
        seed (int): the seed.

    Keyword Args:
        lazy (bool): seed the spaces at the first reset too, so that wrapping leaves the env
            and its generators untouched until then (default ``False``: the spaces now).
    """

    def __init__(self, env: gym.Env, seed: int, *, lazy: bool = False) -> None:
        super().__init__(env)
        self._pending_seed: int | None = int(seed)
        self._spaces_pending = bool(lazy)
        if not lazy:
            self._seed_spaces(int(seed))

    def _seed_spaces(self, seed: int) -> None:
        self.env.action_space.seed(seed)
        self.env.observation_space.seed(seed)

    def drop_pending_seed(self) -> None:
        """Forget the seed not yet used (the env's generators were restored from a file)."""
        self._pending_seed, self._spaces_pending = None, False

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        if seed is None and self._pending_seed is not None:
            seed = self._pending_seed
            if self._spaces_pending:
                self._seed_spaces(seed)
        self._pending_seed, self._spaces_pending = None, False
        return self.env.reset(seed=seed, options=options)


_ROBOTICS_REGISTERED = False


def _register_robotics() -> None:
    global _ROBOTICS_REGISTERED
    if not _ROBOTICS_REGISTERED:
        import gymnasium_robotics

        gym.register_envs(gymnasium_robotics)
        _ROBOTICS_REGISTERED = True


def make_env(
    env_id: str, seed: int | None = None, *, task_kwargs: bool = True, **kwargs: Any
) -> gym.Env:
    """``gymnasium.make(env_id)`` plus the shared wrappers.

    - the registered :class:`~torchrl_mbrl.envs.Task`'s ``make_kwargs`` are passed to
      ``gymnasium.make`` (so that the observation carries what the known reward needs);
      ``kwargs`` override them. ``task_kwargs=False`` leaves them out: the env then has
      gymnasium's standard observation (what MBPO's policy sees; see
      :meth:`~torchrl_mbrl.envs.Task.standard_view`);
    - goal envs (``Dict`` observations) are flattened by :class:`FlattenGoalObservation`;
    - with ``seed``, the first reset and the action space are seeded.

    Args:
        env_id (str): a gymnasium id (Gymnasium-Robotics ids are registered on demand).
        seed (int, optional): seed of the first reset.
        task_kwargs (bool): pass the registered task's ``make_kwargs`` (default ``True``).
        **kwargs: passed to ``gymnasium.make``.

    Examples:
        >>> from torchrl_mbrl.envs import make_env
        >>> env = make_env("FetchReach-v4", seed=0)
        >>> obs, info = env.reset()
        >>> obs.shape
        (16,)
    """
    from torchrl_mbrl.envs.tasks import find_task

    if env_id.startswith(("Fetch", "PointMaze", "AntMaze", "Hand", "Adroit", "FrankaKitchen")):
        _register_robotics()
    task = find_task(env_id)
    make_kwargs = dict(task.make_kwargs) if task is not None and task_kwargs else {}
    make_kwargs.update(kwargs)
    env = gym.make(env_id, **make_kwargs)
    space = env.observation_space
    if isinstance(space, gym.spaces.Dict) and all(k in space.spaces for k in GOAL_KEYS):
        env = FlattenGoalObservation(env)
    if seed is not None:
        env = SeedOnFirstReset(env, seed)
    return env
