"""What PILCO needs to know about an environment: state map, angles, cost, start distribution.

A :class:`PILCOSetup` complements the env's :class:`~torchrl_mbrl.envs.Task`: PILCO propagates
a Gaussian over a *state* (here: the observation, or a map of it), needs the angle dims of
that state, a saturating cost on the trig-augmented state (an analytic expectation needs the
cost in that form; the Task's reward function is an arbitrary callable), the Gaussian of the
start state and the episode length. :func:`get_setup` knows ``mbrl/CartPoleSwingUp-v0`` and
``Pendulum-v1`` (as a swing-up from hanging down, :class:`PendulumSwingUp`).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from torchrl_mbrl.envs.wrappers import make_env
from torchrl_mbrl.pilco.cost import SaturatingCost, cartpole_tip_cost, pendulum_tip_cost

__all__ = ["PILCOSetup", "PendulumSwingUp", "get_setup", "register_setup"]


@dataclasses.dataclass
class PILCOSetup:
    """PILCO's view of one environment.

    Args:
        env_id (str): the id this setup is for.
        make (Callable): ``make(seed) -> gym.Env`` (the env PILCO interacts with).
        state_dim (int): ``D``, the size of PILCO's state.
        angle_dims (tuple of int): angle indices of the state (enter models as sin/cos).
        cost (SaturatingCost): cost on the augmented state ``[state, sin, cos]``.
        init_mean (Sequence[float]): ``[D]`` mean of the start state.
        init_std (Sequence[float]): ``[D]`` std of the start state (diagonal Gaussian).
        episode_steps (int): control steps per rollout (also the planning horizon by default).
        state_fn (Callable, optional): ``obs [..., obs_dim] -> state [..., D]`` (numpy);
            identity by default.
        success_fn (Callable, optional): ``(states [T+1, D], infos) -> bool`` when the env
            does not report ``info["is_success"]``.
        notes (str): what the setup changes about the env.
    """

    env_id: str
    make: Callable[[int | None], gym.Env]
    state_dim: int
    angle_dims: tuple[int, ...]
    cost: SaturatingCost
    init_mean: tuple[float, ...]
    init_std: tuple[float, ...]
    episode_steps: int
    state_fn: Callable[[np.ndarray], np.ndarray] | None = None
    success_fn: Callable[[np.ndarray, list[dict[str, Any]]], bool] | None = None
    notes: str = ""

    def state(self, obs: np.ndarray) -> np.ndarray:
        """PILCO's state ``[..., D]`` of observations ``[..., obs_dim]`` (float64)."""
        obs = np.asarray(obs, dtype=np.float64)
        return obs if self.state_fn is None else np.asarray(self.state_fn(obs), np.float64)

    def init_gaussian(
        self, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean [D], cov [D, D])`` of the start state."""
        mean = torch.tensor(self.init_mean, dtype=dtype, device=device)
        std = torch.tensor(self.init_std, dtype=dtype, device=device)
        return mean, torch.diag(std**2)


class PendulumSwingUp(gym.Wrapper):
    """``Pendulum-v1`` as a swing-up: start hanging down, hold each action ``action_repeat`` steps.

    Pendulum-v1's own reset draws the angle uniformly in ``[-pi, pi]``; the PILCO swing-up
    starts at ``theta = pi`` (down; ``0`` is upright) with ``N(0, init_std^2)`` noise on
    angle and velocity, drawn from the env's seeded ``np_random``. Rewards are the env's own,
    summed over the repeated steps.

    Args:
        env (gym.Env): a ``Pendulum-v1`` env.
        action_repeat (int): env steps per control step (default 2: ``dt = 0.1`` s).
        init_std (float): std of the start noise (default 0.1).
    """

    def __init__(self, env: gym.Env, action_repeat: int = 2, init_std: float = 0.1) -> None:
        super().__init__(env)
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}.")
        self.action_repeat, self.init_std = int(action_repeat), float(init_std)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        _, info = self.env.reset(seed=seed, options=options)
        base = self.env.unwrapped
        noise = self.init_std * base.np_random.standard_normal(2)
        base.state = np.array([math.pi + noise[0], noise[1]])
        return base._get_obs(), info

    def step(self, action: np.ndarray):
        total = 0.0
        for _ in range(self.action_repeat):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            if terminated or truncated:
                break
        return obs, total, terminated, truncated, info


def _pendulum_state(obs: np.ndarray) -> np.ndarray:
    # [cos, sin, theta_dot] -> [theta, theta_dot]; increments are wrapped, so atan2's branch
    # cut at +-pi does not matter.
    return np.stack([np.arctan2(obs[..., 1], obs[..., 0]), obs[..., 2]], axis=-1)


def _pendulum_success(states: np.ndarray, infos: list[dict[str, Any]]) -> bool:
    # Upright (|theta| < 0.2 rad) after each of the last 10 control steps (1 s).
    last = states[-10:, 0]
    return bool(np.all(np.abs(np.arctan2(np.sin(last), np.cos(last))) < 0.2))


def _make_pendulum(seed: int | None) -> gym.Env:
    return PendulumSwingUp(make_env("Pendulum-v1", seed=seed), action_repeat=2, init_std=0.1)


def _make_cartpole(seed: int | None) -> gym.Env:
    # `import torchrl_mbrl` (run before any submodule) registers the id with gymnasium.
    return make_env("mbrl/CartPoleSwingUp-v0", seed=seed)


_SETUPS: dict[str, Callable[[], PILCOSetup]] = {
    "mbrl/CartPoleSwingUp-v0": lambda: PILCOSetup(
        env_id="mbrl/CartPoleSwingUp-v0",
        make=_make_cartpole,
        state_dim=4,
        angle_dims=(2,),
        # augmented state [x, x_dot, theta, theta_dot, sin, cos]; the env's reward is 1 - cost
        cost=cartpole_tip_cost(0.5, 0.25, x_index=0, sin_index=4, cos_index=5),
        init_mean=(0.0, 0.0, 0.0, 0.0),
        init_std=(0.1, 0.1, 0.1, 0.1),
        episode_steps=40,
        notes="the PILCO cart-pole: 40 steps of 0.1 s, state = observation",
    ),
    "Pendulum-v1": lambda: PILCOSetup(
        env_id="Pendulum-v1",
        make=_make_pendulum,
        state_dim=2,
        angle_dims=(0,),
        # augmented state [theta, theta_dot, sin, cos]
        cost=pendulum_tip_cost(1.0, 0.5, sin_index=2, cos_index=3),
        init_mean=(math.pi, 0.0),
        init_std=(0.1, 0.1),
        episode_steps=40,
        state_fn=_pendulum_state,
        success_fn=_pendulum_success,
        notes=(
            "swing-up from hanging down (PendulumSwingUp: start theta = pi + N(0, 0.1^2)), "
            "action repeat 2 (dt = 0.1 s), 40 control steps; state [theta, theta_dot] from "
            "the [cos, sin, theta_dot] observation; success: |theta| < 0.2 over the last 1 s"
        ),
    ),
}


def register_setup(env_id: str, factory: Callable[[], PILCOSetup]) -> None:
    """Make ``PILCO(env_id)`` use ``factory()`` as its setup."""
    _SETUPS[env_id] = factory


def get_setup(env_id: str) -> PILCOSetup:
    """The built-in (or registered) :class:`PILCOSetup` of ``env_id``.

    Raises:
        KeyError: for an id without a setup; the message says how to add one.
    """
    try:
        return _SETUPS[env_id]()
    except KeyError:
        raise KeyError(
            f"PILCO has no setup for {env_id!r} (known: {sorted(_SETUPS)}). Build a "
            "torchrl_mbrl.pilco.PILCOSetup(env_id, make, state_dim, angle_dims, cost, init_mean, "
            "init_std, episode_steps) and pass PILCO(..., setup=...) or register_setup(id, fn)."
        ) from None
