"""Replay buffer that mixes real transitions with model-generated (branch) transitions."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["MixedReplayBuffer"]


class MixedReplayBuffer(ReplayBuffer):
    """
    SB3 ``ReplayBuffer`` of real transitions plus a model pool of synthetic ones (MBPO).

    The real part *is* SB3's ``ReplayBuffer`` (``add``, ``dones * (1 - timeouts)``, ``n_envs``
    and ``VecNormalize`` handling are inherited unchanged). The model pool is a ring buffer of
    torch tensors on ``device`` holding branch transitions written by :meth:`add_model_rows` in
    whole slices. Model rows carry the task's termination as ``done`` and never a timeout: a
    branch that reaches its rollout length is cut, not terminated, so it bootstraps.

    :meth:`sample` draws ``round(real_ratio * batch_size)`` rows from the real data and the rest
    from the model pool, and only real rows while the pool is empty. Actions in both parts are
    in the buffer's [-1, 1] scale (what SB3 stores and what the SAC critic sees).

    The buffer pickles with both parts (``save_replay_buffer`` / ``load_replay_buffer``).

    :param buffer_size: Max number of real transitions
    :param observation_space: Observation space (a ``Box``)
    :param action_space: Action space (a ``Box``)
    :param device: PyTorch device of sampled batches and of the model pool
    :param n_envs: Number of parallel environments
    :param optimize_memory_usage: Must be False (model rows need their own next observations
        and timeouts must be handled)
    :param handle_timeout_termination: Treat time-limit truncations as non-terminal (True)
    :param real_ratio: Fraction of each sampled batch drawn from real data once the model pool
        has rows (default 0.05, the released MBPO configurations)
    :param model_buffer_size: Capacity of the model pool in transitions; MBPO resizes it with
        :meth:`resize_model_pool` as the rollout length changes
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Space,
        action_space: spaces.Space,
        device: th.device | str = "auto",
        n_envs: int = 1,
        optimize_memory_usage: bool = False,
        handle_timeout_termination: bool = True,
        real_ratio: float = 0.05,
        model_buffer_size: int = 0,
    ) -> None:
        if not isinstance(observation_space, spaces.Box):
            raise TypeError(
                f"MixedReplayBuffer needs a Box observation space, got {observation_space}. For "
                "goal (Dict) envs build the env with torchrl_mbrl.envs.make_env, which flattens it."
            )
        if not isinstance(action_space, spaces.Box):
            raise TypeError(f"MixedReplayBuffer needs a Box action space, got {action_space}.")
        if optimize_memory_usage:
            raise ValueError(
                "MixedReplayBuffer does not support optimize_memory_usage=True; pass False."
            )
        if not 0.0 <= real_ratio <= 1.0:
            raise ValueError(f"real_ratio must be in [0, 1], got {real_ratio}.")
        super().__init__(
            buffer_size,
            observation_space,
            action_space,
            device=device,
            n_envs=n_envs,
            optimize_memory_usage=False,
            handle_timeout_termination=handle_timeout_termination,
        )
        self.real_ratio = float(real_ratio)
        self.model_pos = 0
        self.model_full = False
        self._allocate_model_pool(int(model_buffer_size))

    # --- model pool ------------------------------------------------------------------------
    def _allocate_model_pool(self, capacity: int) -> None:
        obs_dim = int(np.prod(self.obs_shape))
        kw: dict[str, Any] = {"device": self.device, "dtype": th.float32}
        self.model_buffer_size = capacity
        self.model_observations = th.zeros((capacity, obs_dim), **kw)
        self.model_next_observations = th.zeros((capacity, obs_dim), **kw)
        self.model_actions = th.zeros((capacity, self.action_dim), **kw)
        self.model_rewards = th.zeros((capacity,), **kw)
        self.model_dones = th.zeros((capacity,), **kw)
        self.model_pos = 0
        self.model_full = False

    def model_size(self) -> int:
        """:return: The number of transitions in the model pool"""
        return self.model_buffer_size if self.model_full else self.model_pos

    def _model_fields(self) -> tuple[th.Tensor, ...]:
        return (
            self.model_observations,
            self.model_actions,
            self.model_next_observations,
            self.model_rewards,
            self.model_dones,
        )

    def _model_order(self) -> th.Tensor:
        """Indices of the stored model rows, oldest first."""
        n = self.model_size()
        start = self.model_pos if self.model_full else 0
        return (th.arange(n, device=self.device) + start) % max(self.model_buffer_size, 1)

    def resize_model_pool(self, capacity: int) -> None:
        """
        Change the model pool's capacity, keeping its newest ``min(capacity, size)`` rows.

        :param capacity: New number of transitions the pool holds
        """
        capacity = int(capacity)
        if capacity == self.model_buffer_size:
            return
        order = self._model_order()
        kept = [f[order[-capacity:]] if capacity > 0 else None for f in self._model_fields()]
        self._allocate_model_pool(capacity)
        if capacity > 0 and len(order) > 0:
            self.add_model_rows(*kept)  # type: ignore[arg-type]

    def add_model_rows(
        self,
        obs: th.Tensor,
        action: th.Tensor,
        next_obs: th.Tensor,
        reward: th.Tensor,
        done: th.Tensor,
    ) -> None:
        """
        Write a batch of model transitions into the pool as (at most two) slices.

        :param obs: Observations ``[N, obs_dim]``
        :param action: Actions in the buffer's [-1, 1] scale ``[N, action_dim]``
        :param next_obs: Model next observations ``[N, obs_dim]``
        :param reward: Model rewards ``[N]``
        :param done: Task terminations ``[N]`` (bool or float); timeouts are always 0
        """
        n = int(obs.shape[0])
        for name, t, width in (
            ("obs", obs, self.model_observations.shape[1]),
            ("next_obs", next_obs, self.model_observations.shape[1]),
            ("action", action, self.action_dim),
        ):
            if t.ndim != 2 or t.shape != (n, width):
                raise ValueError(f"{name} must have shape [{n}, {width}], got {tuple(t.shape)}.")
        if reward.reshape(-1).shape[0] != n or done.reshape(-1).shape[0] != n:
            raise ValueError("reward and done must have one entry per row of obs.")
        cap = self.model_buffer_size
        if n == 0 or cap == 0:
            return
        rows = [
            t.detach().to(device=self.device, dtype=th.float32).reshape(n, -1)
            for t in (obs, action, next_obs, reward, done)
        ]
        if n > cap:  # only the newest rows fit
            rows = [r[n - cap :] for r in rows]
            n = cap
        first = min(n, cap - self.model_pos)
        for field, r in zip(self._model_fields(), rows):
            target = field.view(cap, -1)
            target[self.model_pos : self.model_pos + first] = r[:first]
            if first < n:  # wrap around the ring
                target[: n - first] = r[first:]
        new_pos = self.model_pos + n
        if new_pos >= cap:
            self.model_full = True
        self.model_pos = new_pos % cap

    def clear_model_pool(self) -> None:
        """Drop every model row (the capacity is kept)."""
        self.model_pos = 0
        self.model_full = False

    def model_pool(self) -> dict[str, th.Tensor]:
        """
        :return: The stored model rows, oldest first: ``observations``, ``actions``,
            ``next_observations``, ``rewards``, ``dones`` and ``timeouts`` (all zero)
        """
        order = self._model_order()
        names = ("observations", "actions", "next_observations", "rewards", "dones")
        out = {k: f[order] for k, f in zip(names, self._model_fields())}
        out["timeouts"] = th.zeros_like(out["dones"])
        return out

    # --- real data helpers -----------------------------------------------------------------
    def real_transitions(self) -> tuple[np.ndarray, ...]:
        """
        :return: All stored real transitions, flattened over envs:
            ``(obs [N, o], action [N, a] in [-1, 1], next_obs [N, o], reward [N], done [N])``
            where ``done = dones * (1 - timeouts)`` is the true termination
        """
        n = self.size()
        obs = self.observations[:n].reshape(n * self.n_envs, -1)
        nxt = self.next_observations[:n].reshape(n * self.n_envs, -1)
        act = self.actions[:n].reshape(n * self.n_envs, -1)
        rew = self.rewards[:n].reshape(-1)
        done = (self.dones[:n] * (1 - self.timeouts[:n])).reshape(-1)
        return obs, act, nxt, rew, done

    def latest_transitions(self, steps: int) -> tuple[np.ndarray, ...]:
        """
        :param steps: How many of the newest env steps (each ``n_envs`` transitions)
        :return: Those transitions, as :meth:`real_transitions`
        """
        steps = min(int(steps), self.size())
        idx = (np.arange(self.pos - steps, self.pos)) % self.buffer_size
        n = steps * self.n_envs
        obs = self.observations[idx].reshape(n, -1)
        nxt = self.next_observations[idx].reshape(n, -1)
        act = self.actions[idx].reshape(n, -1)
        rew = self.rewards[idx].reshape(-1)
        done = (self.dones[idx] * (1 - self.timeouts[idx])).reshape(-1)
        return obs, act, nxt, rew, done

    # --- sampling --------------------------------------------------------------------------
    @property
    def device(self) -> th.device:
        return self._device

    @device.setter
    def device(self, device: th.device) -> None:
        # load_replay_buffer reassigns the device: move the model pool along.
        self._device = device
        for name in (
            "model_observations",
            "model_next_observations",
            "model_actions",
            "model_rewards",
            "model_dones",
        ):
            if name in self.__dict__:
                setattr(self, name, getattr(self, name).to(device))

    def num_real_samples(self, batch_size: int) -> int:
        """:return: How many rows of a ``batch_size`` batch :meth:`sample` takes from real data"""
        if self.model_size() == 0:
            return batch_size
        return round(self.real_ratio * batch_size)

    def sample(self, batch_size: int, env: VecNormalize | None = None) -> ReplayBufferSamples:
        """
        Sample a mixed batch: real rows first, then model rows.

        :param batch_size: Number of transitions
        :param env: associated ``VecNormalize`` to normalize observations/rewards
        :return: ``ReplayBufferSamples`` with ``dones`` the true terminations
        """
        n_real = self.num_real_samples(batch_size)
        n_model = batch_size - n_real
        real = super().sample(n_real, env=env) if n_real > 0 else None
        if n_model == 0:
            assert real is not None
            return real
        # numpy's global generator, like SB3's own sampling, so `seed=` covers it.
        idx = np.random.randint(0, self.model_size(), size=n_model)  # noqa: NPY002
        idx = th.as_tensor(idx, device=self.device)
        obs, act, nxt, rew, done = (f[idx] for f in self._model_fields())
        if env is not None:
            obs = self._normalize_torch_obs(obs, env)
            nxt = self._normalize_torch_obs(nxt, env)
            rew = th.as_tensor(
                self._normalize_reward(rew.cpu().numpy(), env), device=self.device
            ).float()
        model = ReplayBufferSamples(obs, act, nxt, done.reshape(-1, 1), rew.reshape(-1, 1))
        if real is None:
            return model
        return ReplayBufferSamples(
            *(th.cat([r.to(m.dtype), m]) for r, m in zip(real[:5], model[:5]))
        )

    def _normalize_torch_obs(self, obs: th.Tensor, env: VecNormalize) -> th.Tensor:
        normed = self._normalize_obs(obs.cpu().numpy(), env)
        return th.as_tensor(normed, device=self.device, dtype=th.float32)
