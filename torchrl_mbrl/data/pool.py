"""The model pool: model-generated (branch) transitions, and how a minibatch mixes them in.

MBPO trains SAC on minibatches whose rows come partly from the real replay buffer and partly
from a pool of model branches (Janner et al., 2019); the value learner of PETS does the same.
:class:`ModelPool` is that pool (a ring buffer of torch tensors), :func:`real_batch_size` the
mixing rule: how many rows of a minibatch are real.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from torchrl_mbrl._common.serialization import load_checkpoint, save_checkpoint
from torchrl_mbrl.models.branches import obs_map, take_rows

__all__ = ["ModelPool", "obs_shape", "real_batch_size"]

Obs = th.Tensor | dict[str, th.Tensor]

_POOL_KIND = "mbpo_model_pool"


def real_batch_size(
    batch_size: int, real_ratio: float, pool_size: int, *, min_real: int = 0
) -> int:
    """How many rows of a ``batch_size`` minibatch come from real data (the rest from the pool).

    ``round(real_ratio * batch_size)`` (at least ``min_real``), or every row while the pool is
    empty.

    Args:
        batch_size (int): rows of the minibatch.
        real_ratio (float): the fraction of real rows, in ``[0, 1]``.
        pool_size (int): rows in the model pool.

    Keyword Args:
        min_real (int): the fewest real rows of a mixed batch (default 0, MBPO's rule).

    Examples:
        >>> real_batch_size(256, 0.05, pool_size=1000), real_batch_size(256, 0.05, pool_size=0)
        (13, 256)
        >>> real_batch_size(8, 0.01, pool_size=1000, min_real=1)
        1
    """
    if pool_size == 0:
        return int(batch_size)
    return max(int(min_real), round(real_ratio * batch_size))


def obs_shape(space: spaces.Space) -> tuple[int, ...] | dict[str, tuple[int, ...]]:
    """The per-row shape of observations of ``space`` (a dict of them for a ``Dict``), as SB3's
    buffers store them (``Discrete``: ``(1,)``; ``MultiDiscrete``: ``(len(nvec),)``).

    Examples:
        >>> obs_shape(spaces.Dict({"a": spaces.Box(0, 1, (2, 3)), "b": spaces.Discrete(4)}))
        {'a': (2, 3), 'b': (1,)}
    """
    if isinstance(space, spaces.Dict):
        return {k: obs_shape(sub) for k, sub in space.spaces.items()}  # type: ignore[misc]
    if isinstance(space, spaces.Discrete):
        return (1,)
    if isinstance(space, spaces.MultiDiscrete):
        return (len(space.nvec),)
    if isinstance(space, (spaces.Box, spaces.MultiBinary)):
        return tuple(int(d) for d in space.shape)
    raise NotImplementedError(f"{space} observation space is not supported")


class ModelPool:
    """Ring buffer of model-generated (branch) transitions, as torch tensors on ``device``.

    Observations keep the layout SB3's buffers give them (``[capacity, *obs_shape]``, one tensor
    per key for a ``Dict`` space), so a pool row and a real row concatenate into one SAC
    minibatch. Actions are in the [-1, 1] buffer scale, ``[capacity, action_dim]``. Rows carry
    the task's (or the learned) termination as ``done`` and never a timeout: a branch cut by the
    rollout length bootstraps.

    :meth:`add` refuses rows with a non-finite value (they are dropped and counted, never
    stored). :meth:`save` / :meth:`load` write and read the pool with
    :func:`torchrl_mbrl._common.serialization.save_checkpoint` (``weights_only`` loading: nothing
    is unpickled). A minibatch mixes the pool with real rows by :func:`real_batch_size`.

    Args:
        observation_space (gymnasium.spaces.Space): the env's observation space (``Box``,
            ``MultiBinary`` or ``Dict``; a flat state is a ``Box`` of shape ``(o,)``).
        action_dim (int): flat action size ``a``.
        capacity (int): number of transitions held (default 0; MBPO resizes it).
        device (torch.device or str): device of the stored tensors (default CPU).

    Examples:
        >>> pool = ModelPool(spaces.Box(-1, 1, (3,)), action_dim=1, capacity=4)
        >>> pool.add(th.zeros(6, 3), th.zeros(6, 1), th.ones(6, 3), th.ones(6), th.zeros(6))
        0
        >>> pool.size(), pool.rows()["next_observations"].shape
        (4, torch.Size([4, 3]))
    """

    def __init__(
        self,
        observation_space: spaces.Space,
        action_dim: int,
        capacity: int = 0,
        device: th.device | str = "cpu",
    ) -> None:
        self.observation_space = observation_space
        self.obs_shape = obs_shape(observation_space)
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
            "observations": take_rows(self.observations, idx),
            "actions": self.actions[idx],
            "next_observations": take_rows(self.next_observations, idx),
            "rewards": self.rewards[idx],
            "dones": self.dones[idx],
        }
        out["timeouts"] = th.zeros_like(out["dones"])  # type: ignore[arg-type]
        return out

    def sample(self, n: int, generator: th.Generator | None = None) -> dict[str, Obs]:
        """
        Draw ``n`` stored rows uniformly with replacement: one ``th.randint(size, (n,))`` from
        ``generator`` on the pool's device, then :meth:`rows` of those indices.

        :param n: Number of rows
        :param generator: Torch generator of the draw (default: torch's global one)
        :return: As :meth:`rows`
        """
        idx = th.randint(self.size(), (int(n),), generator=generator, device=self.device)
        return self.rows(idx)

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
        self.observations = obs_map(lambda t: t.to(self.device), self.observations)
        self.next_observations = obs_map(lambda t: t.to(self.device), self.next_observations)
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
            obs, next_obs = take_rows(obs, keep), take_rows(next_obs, keep)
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

        obs_map(write, self.observations, obs)
        obs_map(write, self.next_observations, next_obs)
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
            state[name] = obs_map(lambda t: t[:n].cpu().clone(), getattr(self, name))
        return state

    def load_ring_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`ring_state`'s output."""
        self._allocate(int(state["capacity"]))
        n = int(state["capacity"]) if state["full"] else int(state["pos"])
        for name in ("observations", "next_observations", "actions", "rewards", "dones"):

            def put(target: th.Tensor, saved: th.Tensor) -> None:
                target[:n] = saved.to(device=target.device, dtype=target.dtype)

            obs_map(put, getattr(self, name), state[name])
        self.pos, self.full = int(state["pos"]), bool(state["full"])

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the pool to ``path`` atomically (tensors only; loads with ``weights_only``)."""
        save_checkpoint(self.state_dict(), path, kind=_POOL_KIND)

    def load(self, path: str | os.PathLike[str]) -> None:
        """Read a pool written by :meth:`save`; never unpickles objects."""
        state = load_checkpoint(path, kind=_POOL_KIND, loader="ModelPool.load")
        self.load_state_dict(state)
