"""The learned terminal value's model data: its branch pool, the real/model batch mix and the
branch rollout.

Internal to :mod:`torchrl_mbrl.pets.terminal_value` (``value_branches > 0``, SAC only), kept
behind these three names so that the value learner can later take the shared pool and branch
rollout instead (one pool, one rollout for MBPO, the value learner and the lenses) with a
local change. Rows are dicts of tensors on one device: ``obs [n, o]``, ``action [n, a]`` (in
``[-1, 1]``), ``next_obs [n, o]``, ``reward [n]`` and ``terminated [n]`` (float 0/1).
"""

from __future__ import annotations

from collections.abc import Callable

import torch

__all__ = ["BranchPool", "mixed_batch", "roll_out_branches"]

Rows = dict[str, torch.Tensor]


class BranchPool:
    """A ring buffer of the newest ``capacity`` model transitions.

    Args:
        capacity (int): rows kept; a push beyond it overwrites the oldest rows.

    Keyword Args:
        device: where the rows live.

    Attributes:
        rows (dict of Tensor): the storage, ``[capacity, *]`` per key (empty before the first
            push); the first :attr:`size` rows are filled. pos (int): the next row written.

    Examples:
        >>> pool = BranchPool(3)
        >>> pool.push({"obs": torch.arange(4.0)[:, None]})  # 4 rows into 3: the newest 3 stay
        >>> len(pool), pool.pos, pool.rows["obs"].squeeze(-1).tolist()
        (3, 0, [1.0, 2.0, 3.0])
        >>> pool.sample(5, torch.Generator().manual_seed(0))["obs"].shape
        torch.Size([5, 1])
    """

    def __init__(self, capacity: int, *, device: torch.device | str = "cpu") -> None:
        self.capacity = int(capacity)
        self.device = torch.device(device)
        self.rows: Rows = {}
        self.size = 0
        self.pos = 0

    def __len__(self) -> int:
        return self.size

    def push(self, rows: Rows) -> None:
        """Write ``rows`` (``[n, *]`` per key) after the newest ones (only the last
        ``capacity`` of them when ``n`` exceeds it)."""
        cap = self.capacity
        if not self.rows:
            self.rows = {k: torch.zeros((cap, *v.shape[1:]), dtype=v.dtype, device=self.device)
                         for k, v in rows.items()}
        n = next(iter(rows.values())).shape[0]
        if n > cap:
            rows, n = {k: v[-cap:] for k, v in rows.items()}, cap
        idx = (self.pos + torch.arange(n, device=self.device)) % cap
        for k, v in rows.items():
            self.rows[k][idx] = v
        self.pos = (self.pos + n) % cap
        self.size = min(cap, self.size + n)

    def sample(self, n: int, generator: torch.Generator) -> Rows:
        """``n`` rows drawn uniformly with replacement (one ``randint`` from ``generator``)."""
        idx = torch.randint(self.size, (n,), generator=generator, device=self.device)
        return {k: v[idx] for k, v in self.rows.items()}

    def filled(self) -> Rows:
        """The filled rows ``[size, *]`` in storage order, on the CPU (a checkpoint's)."""
        return {k: v[: self.size].cpu() for k, v in self.rows.items()}

    def clear(self) -> None:
        """Drop every row (the storage too)."""
        self.rows, self.size, self.pos = {}, 0, 0


def mixed_batch(
    real: Rows,
    real_size: int,
    pool: BranchPool,
    batch_size: int,
    real_ratio: float,
    generator: torch.Generator,
) -> Rows:
    """A batch of ``batch_size`` rows: ``max(1, round(batch_size * real_ratio))`` from the
    real replay, the rest from ``pool`` (all from the real replay while the pool is empty).

    The real rows come first, drawn first: one ``randint(real_size, (n_real,))`` over the
    first ``real_size`` rows of ``real``, then one ``randint(len(pool), (n_model,))``, both
    from ``generator``. With model rows, the batch has the pool's keys.

    Examples:
        >>> pool = BranchPool(4)
        >>> pool.push({"obs": torch.ones(4, 1)})
        >>> real = {"obs": torch.zeros(8, 1)}
        >>> b = mixed_batch(real, 8, pool, 10, 0.2, torch.Generator().manual_seed(0))
        >>> b["obs"].squeeze(-1).tolist()
        [0.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]
    """
    device = next(iter(real.values())).device
    n_real = batch_size if len(pool) == 0 else max(1, round(batch_size * real_ratio))
    idx = torch.randint(real_size, (n_real,), generator=generator, device=device)
    batch = {k: v[idx] for k, v in real.items()}
    if n_real < batch_size:
        model = pool.sample(batch_size - n_real, generator)
        batch = {k: torch.cat([batch[k], model[k]]) for k in model}
    return batch


def roll_out_branches(
    start_obs: torch.Tensor,
    length: int,
    *,
    policy: Callable[[torch.Tensor], torch.Tensor],
    dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
    score: Callable[[torch.Tensor, torch.Tensor, torch.Tensor], Rows],
    push: Callable[[Rows], None],
) -> tuple[int, int]:
    """Step model branches from ``start_obs`` `[n, o]` for up to ``length`` steps.

    Each step: ``action = policy(obs)`` `[m, a]` (env units), ``next_obs = dynamics(obs,
    action)`` `[m, o]`; rows with a non-finite ``next_obs`` are cut; ``score(obs, action,
    next_obs)`` makes the rows (reward, termination) and ``push`` stores them; the branches
    that did not terminate go on from their ``next_obs``. Random draws are the policy's, then
    the dynamics', step after step.

    Returns:
        ``(rows stored, rows cut as non-finite)``.

    Examples:
        >>> stored = []
        >>> roll_out_branches(
        ...     torch.zeros(2, 1), 3, policy=torch.zeros_like,
        ...     dynamics=lambda o, a: o + 1,
        ...     score=lambda o, a, n: {"obs": o, "terminated": (n[:, 0] >= 2).float()},
        ...     push=stored.append)
        (4, 0)
    """
    obs = start_obs
    num_rows = num_cut = 0
    for _ in range(length):
        action = policy(obs)
        nxt = dynamics(obs, action).reshape(-1, obs.shape[-1]).to(obs.device)
        ok = torch.isfinite(nxt).all(-1)
        num_cut += int((~ok).sum())
        if not bool(ok.all()):
            obs, action, nxt = obs[ok], action[ok], nxt[ok]
        if obs.shape[0] == 0:
            break
        rows = score(obs, action, nxt)
        push(rows)
        num_rows += obs.shape[0]
        obs = nxt[rows["terminated"] == 0]
        if obs.shape[0] == 0:
            break
    return num_rows, num_cut
