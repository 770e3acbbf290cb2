"""MBPO's model pool and the mixed view that samples it beside the user's real replay buffer."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.preprocessing import get_obs_shape
from stable_baselines3.common.type_aliases import DictReplayBufferSamples, ReplayBufferSamples
from stable_baselines3.common.vec_env import VecNormalize

from torchrl_mbrl._common.serialization import load_checkpoint, save_checkpoint

__all__ = ["MixedReplayBuffer", "ModelPool"]

Obs = th.Tensor | dict[str, th.Tensor]

_POOL_KIND = "mbpo_model_pool"


def _obs_map(fn: Any, *obs: Any) -> Any:
    """Apply ``fn`` to a tensor observation or to each key of dict observations."""
    if isinstance(obs[0], dict):
        return {k: fn(*(o[k] for o in obs)) for k in obs[0]}
    return fn(*obs)


def _take(obs: Any, idx: th.Tensor | np.ndarray | int | list[int]) -> Any:
    """Rows ``idx`` of a tensor/array observation or of each key of a dict observation."""
    if isinstance(obs, dict):
        return {k: v[idx] for k, v in obs.items()}
    return obs[idx]


class ModelPool:
    """
    Ring buffer of model-generated (branch) transitions, as torch tensors on ``device``.

    Observations keep the layout SB3's buffers give them (``[capacity, *obs_shape]``, one tensor
    per key for a ``Dict`` space), so a pool row and a real row concatenate into one SAC
    minibatch. Actions are in the [-1, 1] buffer scale, ``[capacity, action_dim]``. Rows carry
    the task's (or the learned) termination as ``done`` and never a timeout: a branch cut by the
    rollout length bootstraps.

    :meth:`add` refuses rows with a non-finite value (they are dropped and counted, never
    stored). :meth:`save` / :meth:`load` write and read the pool with
    :func:`torchrl_mbrl._common.serialization.save_checkpoint` (``weights_only`` loading: nothing
    is unpickled).

    :param observation_space: The env's observation space (``Box``, ``MultiBinary`` or ``Dict``)
    :param action_dim: Flat action size
    :param capacity: Number of transitions held (default 0; MBPO resizes it)
    :param device: PyTorch device of the stored tensors (CPU default)
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_dim: int,
        capacity: int = 0,
        device: th.device | str = "cpu",
    ) -> None:
        self.observation_space = observation_space
        self.obs_shape = get_obs_shape(observation_space)
        self.action_dim = int(action_dim)
        self.device = th.device(device)
        self.capacity = 0
        self.pos = 0
        self.full = False
        self._allocate(int(capacity))

    # --- storage ---------------------------------------------------------------------------
    def _obs_dtype(self, key: str | None) -> th.dtype:
        space = self.observation_space[key] if key is not None else self.observation_space
        return th.uint8 if space.dtype == np.uint8 else th.float32

    def _empty_obs(self, capacity: int) -> Obs:
        if isinstance(self.obs_shape, dict):
            return {
                k: th.zeros((capacity, *shape), dtype=self._obs_dtype(k), device=self.device)
                for k, shape in self.obs_shape.items()
            }
        return th.zeros(
            (capacity, *self.obs_shape), dtype=self._obs_dtype(None), device=self.device
        )

    def _allocate(self, capacity: int) -> None:
        if capacity < 0:
            raise ValueError(f"capacity must be >= 0, got {capacity}.")
        kw: dict[str, Any] = {"device": self.device, "dtype": th.float32}
        self.capacity = capacity
        self.observations = self._empty_obs(capacity)
        self.next_observations = self._empty_obs(capacity)
        self.actions = th.zeros((capacity, self.action_dim), **kw)
        self.rewards = th.zeros((capacity,), **kw)
        self.dones = th.zeros((capacity,), **kw)
        self.pos = 0
        self.full = False

    def size(self) -> int:
        """:return: The number of transitions in the pool"""
        return self.capacity if self.full else self.pos

    def _order(self) -> th.Tensor:
        """Indices of the stored rows, oldest first."""
        n = self.size()
        start = self.pos if self.full else 0
        return (th.arange(n, device=self.device) + start) % max(self.capacity, 1)

    def rows(self, idx: th.Tensor | None = None) -> dict[str, Obs]:
        """
        :param idx: Row indices (default: every stored row, oldest first)
        :return: ``observations``, ``actions``, ``next_observations``, ``rewards`` ``[N]``,
            ``dones`` ``[N]`` and ``timeouts`` ``[N]`` (all zero) of those rows
        """
        idx = self._order() if idx is None else idx
        out: dict[str, Obs] = {
            "observations": _take(self.observations, idx),
            "actions": self.actions[idx],
            "next_observations": _take(self.next_observations, idx),
            "rewards": self.rewards[idx],
            "dones": self.dones[idx],
        }
        out["timeouts"] = th.zeros_like(out["dones"])  # type: ignore[arg-type]
        return out

    def resize(self, capacity: int) -> None:
        """
        Change the capacity, keeping the newest ``min(capacity, size)`` rows.

        :param capacity: New number of transitions held
        """
        capacity = int(capacity)
        if capacity == self.capacity:
            return
        kept = self.rows(self._order()[-capacity:] if capacity > 0 else self._order()[:0])
        self._allocate(capacity)
        if capacity > 0 and kept["actions"].shape[0] > 0:  # type: ignore[union-attr]
            self.add(
                kept["observations"],
                kept["actions"],  # type: ignore[arg-type]
                kept["next_observations"],
                kept["rewards"],  # type: ignore[arg-type]
                kept["dones"],  # type: ignore[arg-type]
            )

    def clear(self) -> None:
        """Drop every row (the capacity is kept)."""
        self.pos = 0
        self.full = False

    def to(self, device: th.device | str) -> ModelPool:
        """Move the stored tensors to ``device`` (in place); returns ``self``."""
        self.device = th.device(device)
        self.observations = _obs_map(lambda t: t.to(self.device), self.observations)
        self.next_observations = _obs_map(lambda t: t.to(self.device), self.next_observations)
        for name in ("actions", "rewards", "dones"):
            setattr(self, name, getattr(self, name).to(self.device))
        return self

    # --- writing ---------------------------------------------------------------------------
    def _check_obs(self, name: str, obs: Obs, n: int) -> None:
        want = self.obs_shape
        if isinstance(want, dict):
            if not isinstance(obs, dict) or set(obs) != set(want):
                raise ValueError(f"{name} must be a dict with keys {sorted(want)}.")
            shapes = {k: (tuple(obs[k].shape), (n, *want[k])) for k in want}
        else:
            if not isinstance(obs, th.Tensor):
                raise ValueError(f"{name} must be a tensor [N, *{want}].")
            shapes = {name: (tuple(obs.shape), (n, *want))}
        for key, (got, expected) in shapes.items():
            if got != expected:
                raise ValueError(
                    f"{name}[{key!r}] must have shape {list(expected)}, got {list(got)}."
                )

    def add(
        self,
        obs: Obs,
        action: th.Tensor,
        next_obs: Obs,
        reward: th.Tensor,
        done: th.Tensor,
    ) -> int:
        """
        Write a batch of model transitions as (at most two) slices of the ring.

        Rows holding a NaN or inf anywhere are not stored.

        :param obs: Observations ``[N, *obs_shape]`` (a dict of them for ``Dict`` spaces)
        :param action: Actions in the buffer's [-1, 1] scale ``[N, action_dim]``
        :param next_obs: Model next observations, as ``obs``
        :param reward: Model rewards ``[N]``
        :param done: Terminations ``[N]`` (bool or float); timeouts are always 0
        :return: How many rows were cut for non-finite values
        """
        n = int(action.shape[0])
        if n == 0:
            return 0
        self._check_obs("obs", obs, n)
        self._check_obs("next_obs", next_obs, n)
        if action.shape != (n, self.action_dim):
            raise ValueError(
                f"action must have shape [{n}, {self.action_dim}], got {list(action.shape)}."
            )
        reward, done = reward.reshape(-1), done.reshape(-1)
        if reward.shape[0] != n or done.shape[0] != n:
            raise ValueError("reward and done must have one entry per row of action.")
        finite = th.isfinite(action).all(-1) & th.isfinite(reward)
        for part in (obs, next_obs):
            for t in part.values() if isinstance(part, dict) else (part,):
                if t.is_floating_point():
                    finite &= (
                        th.isfinite(t.reshape(n, -1)).all(-1).to(finite.device) if n else finite
                    )
        cut = int(n - finite.sum())
        if cut:
            keep = finite.nonzero().reshape(-1)
            obs, next_obs = _take(obs, keep), _take(next_obs, keep)
            action, reward, done = action[keep], reward[keep], done[keep]
            n -= cut
        cap = self.capacity
        if n == 0 or cap == 0:
            return cut
        start = max(0, n - cap)  # only the newest rows fit
        n -= start
        first = min(n, cap - self.pos)

        def write(target: th.Tensor, rows: th.Tensor) -> None:
            rows = (
                rows[start:]
                .to(device=self.device, dtype=target.dtype)
                .reshape(n, *target.shape[1:])
            )
            target[self.pos : self.pos + first] = rows[:first]
            if first < n:  # wrap around the ring
                target[: n - first] = rows[first:]

        _obs_map(write, self.observations, obs)
        _obs_map(write, self.next_observations, next_obs)
        write(self.actions, action)
        write(self.rewards, reward)
        write(self.dones, done)
        if self.pos + n >= cap:
            self.full = True
        self.pos = (self.pos + n) % cap
        return cut

    # --- persistence -----------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """:return: The stored rows (oldest first, on CPU) and the capacity: tensors and ints"""
        rows = self.rows()
        state: dict[str, Any] = {"capacity": self.capacity, "action_dim": self.action_dim}
        for name, value in rows.items():
            if name == "timeouts":
                continue
            if isinstance(value, dict):
                state[name] = {k: v.cpu() for k, v in value.items()}
            else:
                state[name] = value.cpu()
        return state

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Replace the pool by ``state`` (from :meth:`state_dict`)."""
        if int(state["action_dim"]) != self.action_dim:
            raise ValueError(
                f"the saved pool has action_dim={state['action_dim']}, this one {self.action_dim}."
            )
        self._allocate(int(state["capacity"]))
        self.add(
            state["observations"],
            state["actions"],
            state["next_observations"],
            state["rewards"],
            state["dones"],
        )

    def ring_state(self) -> dict[str, Any]:
        """The pool exactly as stored (ring positions kept, for a resumed run to sample the
        same rows): ``capacity``, ``pos``, ``full`` and the filled part of each tensor."""
        n = self.size()
        state: dict[str, Any] = {"capacity": self.capacity, "pos": self.pos, "full": self.full}
        for name in ("observations", "next_observations", "actions", "rewards", "dones"):
            state[name] = _obs_map(lambda t: t[:n].cpu().clone(), getattr(self, name))
        return state

    def load_ring_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`ring_state`'s output."""
        self._allocate(int(state["capacity"]))
        n = int(state["capacity"]) if state["full"] else int(state["pos"])
        for name in ("observations", "next_observations", "actions", "rewards", "dones"):

            def put(target: th.Tensor, saved: th.Tensor) -> None:
                target[:n] = saved.to(device=target.device, dtype=target.dtype)

            _obs_map(put, getattr(self, name), state[name])
        self.pos, self.full = int(state["pos"]), bool(state["full"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the pool to ``path`` atomically (tensors only; loads with ``weights_only``)."""
        save_checkpoint(self.state_dict(), path, kind=_POOL_KIND)

    def load(self, path: str | os.PathLike[str]) -> None:
        """Read a pool written by :meth:`save`; never unpickles objects."""
        state = load_checkpoint(path, kind=_POOL_KIND, loader="ModelPool.load")
        self.load_state_dict(state)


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
        if self.pool.size() == 0:
            return batch_size
        return round(self.real_ratio * batch_size)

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
        obs, nxt = (_obs_map(lambda t: t.to(dev), o) for o in (obs, nxt))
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
            _obs_map(cat, real.observations, obs),  # type: ignore[arg-type]
            cat(real.actions, act),
            _obs_map(cat, real.next_observations, nxt),  # type: ignore[arg-type]
            cat(real.dones, done),
            cat(real.rewards, rew),
            discounts,
        )

    def _normalize(self, obs: Obs, env: VecNormalize) -> Obs:
        as_np = _obs_map(lambda t: t.cpu().numpy(), obs)
        normed = self.real._normalize_obs(as_np, env)  # type: ignore[arg-type]
        return _obs_map(lambda a: th.as_tensor(a, dtype=th.float32), normed)

    def save_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Write the model pool to ``path`` (see :meth:`ModelPool.save`; never a pickle)."""
        self.pool.save(path)

    def load_model_pool(self, path: str | os.PathLike[str]) -> None:
        """Read a model pool written by :meth:`save_model_pool` (``weights_only`` loading)."""
        self.pool.load(path)
