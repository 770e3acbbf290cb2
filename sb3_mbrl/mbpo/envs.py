"""The envs MBPO builds from an id, and what it reads of a given env (id, ``compute_reward``)."""

from __future__ import annotations

from typing import Any

from stable_baselines3.common.vec_env import VecEnv

__all__ = ["gym_env_id", "has_compute_reward", "make_env_for", "vec_env_id"]


def make_env_for(env_id: str, policy: Any, observation: str = "standard") -> Any:
    """The env ``MBPO(policy, env_id)`` builds.

    ``observation="standard"``: gymnasium's standard observation, the one
    ``SAC(policy, env_id)`` sees (no task ``make_kwargs``); ``"make_env"``: the registered
    task's observation (:func:`torchrl_mbrl.envs.make_env`; agents saved before MBPO used the
    standard one). Goal dicts are flattened for ``MlpPolicy`` and kept for
    ``MultiInputPolicy``.
    """
    from torchrl_mbrl.envs.wrappers import FlattenGoalObservation, make_env

    if observation not in ("standard", "make_env"):
        raise ValueError(f"observation must be 'standard' or 'make_env', got {observation!r}.")
    env = make_env(env_id, task_kwargs=observation == "make_env")
    multi = policy == "MultiInputPolicy" or getattr(policy, "__name__", "") == "MultiInputPolicy"
    if multi and isinstance(env, FlattenGoalObservation):
        env = env.env
    return env


def gym_env_id(env: Any) -> str | None:
    """The id of a gymnasium env's (or a VecEnv's first env's) spec, else ``None``."""
    if isinstance(env, VecEnv):
        return vec_env_id(env)
    return getattr(getattr(env, "spec", None), "id", None)


def has_compute_reward(env: VecEnv) -> bool:
    """Whether the VecEnv's envs have a ``compute_reward`` (a gymnasium-robotics goal env)."""
    try:
        return bool(env.has_attr("compute_reward"))
    except (AttributeError, IndexError):
        return False


def vec_env_id(env: VecEnv) -> str | None:
    """The id of a VecEnv's first env's spec, else ``None``."""
    try:
        spec = env.get_attr("spec", indices=[0])[0]
    except (AttributeError, IndexError):
        return None
    return getattr(spec, "id", None)
