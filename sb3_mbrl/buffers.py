"""MBPO's mixed view: the user's real replay buffer and the model pool, sampled as one.

:class:`ModelPool` lives in :mod:`torchrl_mbrl.data.pool` (re-exported here);
:func:`real_transitions` reads the transitions stored in any SB3 replay buffer.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from torchrl_mbrl.data.pool import ModelPool, real_batch_size
from torchrl_mbrl.models.branches import Obs, obs_map

__all__ = ["MixedReplayBuffer", "ModelPool", "num_real", "real_indices", "real_transitions"]


def num_real(rb: ReplayBuffer | None) -> int:
    """:return: The number of real transitions stored (over all envs; 0 without a buffer)"""
    return 0 if rb is None else int(rb.size() * rb.n_envs)


def real_indices(rb: ReplayBuffer, steps: int | None = None) -> np.ndarray:
    """
    Buffer positions of the stored env steps, oldest first.

    :param rb: An SB3 replay buffer (any subclass)
    :param steps: Only the newest this many env steps (default: all)
    :return: Positions ``[T]`` along the buffer's first axis (without the one whose
        observation was overwritten, under ``optimize_memory_usage`` with a full buffer)
    """
    size = rb.size()
    if steps is None:
        idx = np.arange(size)
    else:
        steps = min(int(steps), size)
        idx = np.arange(rb.pos - steps, rb.pos) % rb.buffer_size
    if rb.optimize_memory_usage and rb.full:
        idx = idx[idx != rb.pos]  # its observation was overwritten by the newest next_obs
    return idx


def real_transitions(
    rb: ReplayBuffer, steps: int | None = None
) -> tuple[Any, np.ndarray, Any, np.ndarray, np.ndarray]:
    """
    The transitions stored in an SB3 replay buffer, flattened over envs.

    :param rb: An SB3 replay buffer (any subclass)
    :param steps: Only the newest this many env steps (default: all)
    :return: ``(obs, action, next_obs, reward [N], terminated [N])``: observations
        ``[N, *obs_shape]`` (a dict of them for Dict spaces), actions ``[N, a]`` in the
        [-1, 1] scale, ``terminated = dones * (1 - timeouts)`` (truncations are not
        terminations); rows ``t * n_envs + e``
    """
    idx = real_indices(rb, steps)
    n = len(idx) * rb.n_envs

    def rows(arr: np.ndarray) -> np.ndarray:
        return arr[idx].reshape(n, *arr.shape[2:])

    obs = obs_map(rows, rb.observations)
    if rb.optimize_memory_usage:
        nxt = rb.observations[(idx + 1) % rb.buffer_size].reshape(n, *rb.observations.shape[2:])
    else:
        nxt = obs_map(rows, rb.next_observations)
    act = rows(rb.actions).reshape(n, -1)
    rew = rows(rb.rewards).reshape(-1)
    timeouts = rows(rb.timeouts) if getattr(rb, "handle_timeout_termination", False) else 0.0
    done = (rows(rb.dones) * (1 - timeouts)).reshape(-1)
    return obs, act, nxt, rew, done


class MixedReplayBuffer:
    """
    The user's real replay buffer composed with MBPO's model pool, sampled as one.

    The real part is whatever buffer SAC would build (``ReplayBuffer``, ``DictReplayBuffer``,
    ``NStepReplayBuffer``, ``HerReplayBuffer`` or a subclass, with its own kwargs); it is used
    unchanged, so n-step returns and HER relabelling apply to the real rows exactly as under
    SAC. :meth:`sample` draws ``round(real_ratio * batch_size)`` rows from the real buffer and
    the rest uniformly from the pool (only real rows while the pool is empty). Model rows are
    one-step transitions: when the real samples carry n-step ``discounts``, model rows get
    ``gamma``.

    :param real: The real replay buffer (SB3's ``ReplayBuffer`` or a subclass)
    :param pool: The model pool
    :param real_ratio: Fraction of each batch drawn from real data (default 0.05, the released
        MBPO configurations)
    :param gamma: Discount of a model row when the real rows are n-step (default 0.99)
    """

    def __init__(
        self, real: ReplayBuffer, pool: ModelPool, real_ratio: float = 0.05, gamma: float = 0.99
    ) -> None:
        if not isinstance(real, ReplayBuffer):
            raise TypeError(f"real must be an SB3 ReplayBuffer, got {type(real).__name__}.")
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}.")
        self.real = real
        self.pool = pool
        self.real_ratio = float(real_ratio)
        self.gamma = float(gamma)

    def num_real_samples(self, batch_size: int) -> int:
        """:return: How many rows of a ``batch_size`` batch :meth:`sample` takes from real data"""
        return real_batch_size(batch_size, self.real_ratio, self.pool.size())

    def sample(
        self, batch_size: int, env: VecNormalize | None = None
    ) -> ReplayBufferSamples | DictReplayBufferSamples:
        """
        Sample a mixed batch: real rows first, then model rows.

        :param batch_size: Number of transitions
        :param env: Associated ``VecNormalize`` to normalize observations/rewards
        :return: The real buffer's sample type, ``dones`` the true terminations
        """
        n_real = self.num_real_samples(batch_size)
        n_model = batch_size - n_real
        real = self.real.sample(n_real, env=env) if n_real > 0 else None
        if n_model == 0:
            assert real is not None
            return real
        # numpy's global generator, like SB3's own sampling, so `seed=` covers it.
        idx = np.random.randint(0, self.pool.size(), size=n_model)  # noqa: NPY002
        rows = self.pool.rows(th.as_tensor(idx, device=self.pool.device))
        obs, nxt, rew = rows["observations"], rows["next_observations"], rows["rewards"]
        if env is not None:
            obs, nxt = self._normalize(obs, env), self._normalize(nxt, env)
            rew = th.as_tensor(self.real._normalize_reward(rew.cpu().numpy(), env))
        dev = self.real.device
        obs, nxt = (obs_map(lambda t: t.to(dev), o) for o in (obs, nxt))
        act, rew = rows["actions"].to(dev), rew.to(dev, th.float32).reshape(-1, 1)  # type: ignore[union-attr]
        done = rows["dones"].to(dev).reshape(-1, 1)  # type: ignore[union-attr]
        cls = DictReplayBufferSamples if isinstance(obs, dict) else ReplayBufferSamples
        if real is None:
            return cls(obs, act, nxt, done, rew)  # type: ignore[arg-type]

        def cat(r: th.Tensor, m: th.Tensor) -> th.Tensor:
            return th.cat([r, m.to(r.dtype).reshape(m.shape[0], *r.shape[1:])])

        discounts = None
        if real.discounts is not None:
            discounts = cat(real.discounts, th.full_like(rew, self.gamma))
        return cls(
            obs_map(cat, real.observations, obs),  # type: ignore[arg-type]
            cat(real.actions, act),
            obs_map(cat, real.next_observations, nxt),  # type: ignore[arg-type]
            cat(real.dones, done),
            cat(real.rewards, rew),
            discounts,
        )

    def _normalize(self, obs: Obs, env: VecNormalize) -> Obs:
        as_np = obs_map(lambda t: t.cpu().numpy(), obs)
        normed = self.real._normalize_obs(as_np, env)  # type: ignore[arg-type]
        return obs_map(lambda a: th.as_tensor(a, dtype=th.float32), normed)

    def save_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Write the model pool to ``path`` (see :meth:`ModelPool.save`; never a pickle)."""
        self.pool.save(path)

    def load_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Read a model pool written by :meth:`save_model_pool` (``weights_only`` loading)."""
        self.pool.load(path)
