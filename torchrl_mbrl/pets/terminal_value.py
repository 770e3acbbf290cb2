"""Learned terminal values for value-guided PETS: an extension, off by default.

Baseline PETS scores a candidate by its model return over the horizon ``H`` only. On tasks
with an alive bonus (InvertedPendulum, Hopper) every candidate that survives the horizon
scores the same, so the planner cannot see a slow drift towards failure beyond ``H``. Later
methods that combine short-horizon MPC with a learned value (POLO, LOOP, TD-MPC) add
``discount**H * V(s_H)`` to each return; :class:`~torchrl_mbrl.planners.PETSPlanner` takes such
a ``terminal_value`` and this module learns one while PETS collects
(``PETS(..., terminal_value="sac")``, ``mbrl train pets --terminal-value sac``).
Its settings are :class:`~torchrl_mbrl.pets.config.ValueConfig`; with ``value_branches``
the SAC learner also learns from model branches: the shared
:func:`~torchrl_mbrl.models.branches.rollout_branches` into the shared
:class:`~torchrl_mbrl.data.pool.ModelPool`, mixed by
:func:`~torchrl_mbrl.data.pool.real_batch_size`, as MBPO's are.

Two learners, both off-policy on the PETS loop's real transitions, with rewards and
terminations from the task's own functions (the same ones the planner scores with, so the
value is in the planner's reward units):

- :class:`SACValueLearner` (``"sac"``): a soft actor-critic (twin Q, Polyak targets,
  learned entropy coefficient) whose value is ``V(s) = min_i Q_i(s, mu(s))`` at the actor's
  deterministic action; the value of an improving policy, learned from the planner's data.
- :class:`TDValueLearner` (``"td"``): a state-value network fitted by TD(lambda) along the
  stored episodes (``value_lambda=1``: the discounted return to the episode's end,
  bootstrapped at truncations; ``0``: TD(0), ``V(s) <- r + gamma (1 - terminated)
  V_target(s')``): the value of the data's own behaviour (the planner with its random start),
  as POLO learns the value of its MPC policy.

Truncation by time limit is not termination: its transitions bootstrap. Both learners are
plain torch, because every draw must come from the learner's own ``torch.Generator`` (its
stream of :func:`~torchrl_mbrl._common.config.spawn_seeds`), so that a run is reproducible and its
checkpoint resumes the same stream; TorchRL's ``SACLoss`` samples from torch's global
generator, which nothing in the PETS loop draws from. (It was also 1.8x slower per gradient
step here: 49 vs 27 ms, 64 x 64 networks, batch 256, one thread on the loaded 2-core Xeon.)
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np
import torch
from gymnasium import spaces
from torch import nn
from torchrl.modules import MLP

from torchrl_mbrl.data.pool import ModelPool, real_batch_size
from torchrl_mbrl.envs.tasks import Task
from torchrl_mbrl.models.branches import FunctionModel, rollout_branches
from torchrl_mbrl.pets.config import ValueConfig

__all__ = ["SACValueLearner", "TDValueLearner", "ValueLearner", "make_value_learner"]


#: the value replay's keys -> the :class:`~torchrl_mbrl.data.pool.ModelPool` rows' names
_POOL_KEYS = {"obs": "observations", "action": "actions", "next_obs": "next_observations",
              "reward": "rewards", "terminated": "dones"}


def _mlp(n_in: int, n_out: int, hidden: tuple[int, ...], device: torch.device,
         generator: torch.Generator) -> nn.Module:
    """An MLP whose initial weights come from ``generator`` (a CPU one), not torch's global
    generator: two learners with the same seed start from the same weights."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
        net = MLP(in_features=n_in, out_features=n_out, num_cells=list(hidden),
                  activation_class=nn.ReLU)
    return net.to(device)


def _polyak(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.lerp_(s, tau)


class ValueLearner(nn.Module):
    """Base of the learned terminal values: a replay of the loop's real transitions and the
    ``update`` / ``forward`` protocol :class:`~torchrl_mbrl.pets.PETS` drives.

    The loop calls :meth:`add` with each stored real transition (rewards and terminations
    are computed with ``task.reward_fn`` / ``task.termination_fn``), which owes ``utd``
    gradient steps per transition; :meth:`update` pays what is owed, sampling batches
    uniformly (with replacement) from all transitions so far. Calling the learner maps
    observations ``[*, o]`` to values ``[*]`` (no gradient), the planner's
    ``terminal_value``.

    With ``value_branches > 0`` (SAC only) each stored transition also owes that many model
    branches: before its gradient steps :meth:`update` starts them from real states drawn
    uniformly from the replay, steps them ``value_branch_length`` times with the actor's
    sampled actions through the dynamics :meth:`set_dynamics` gave (the PETS ensemble), scores
    them with the task's reward and termination, and keeps the newest
    ``value_branch_capacity`` model transitions; each batch then takes ``value_real_ratio`` of
    its rows from the real replay and the rest from the model's (as MBPO does).

    Args:
        task (Task): the reward and termination the value is learned under.
        action_low (Tensor): `[a]` lower action bounds (env units).
        action_high (Tensor): `[a]` upper action bounds.
        config (ValueConfig): the learner's settings.

    Keyword Args:
        device: where the networks and the replay live (CPU default).
        seed (int, optional): seeds the learner's generator (``None``: from the OS).
    """

    kind: ClassVar[str] = ""

    def __init__(
        self,
        task: Task,
        action_low: torch.Tensor,
        action_high: torch.Tensor,
        config: ValueConfig,
        *,
        device: torch.device | str = "cpu",
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self.task = task
        self.config = config
        self.device = torch.device(device)
        self.obs_dim, self.action_dim = task.obs_dim, task.action_dim
        self.gamma = float(config.value_discount)
        self.register_buffer("action_low", action_low.reshape(-1).float().to(self.device))
        self.register_buffer("action_high", action_high.reshape(-1).float().to(self.device))
        self.generator = torch.Generator(device=self.device)
        self._init_generator = torch.Generator()  # the networks' initial weights
        if seed is None:
            self.generator.seed()
            self._init_generator.seed()
        else:
            self.generator.manual_seed(int(seed))
            self._init_generator.manual_seed(int(seed) + 1)
        self._size = 0
        self._data: dict[str, torch.Tensor] = {}
        self.owed_updates = 0
        self.num_updates = 0
        self._stats: dict[str, float] = {}
        self._stat_count = 0
        self.dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None
        self.owed_branches = 0
        #: the model branches' rows (``value_branches > 0``); its storage is allocated (at
        #: ``value_branch_capacity``) by the first push
        self.branch_pool = ModelPool(
            spaces.Box(-np.inf, np.inf, (self.obs_dim,), dtype=np.float32), self.action_dim,
            capacity=0, device=self.device,
        )
        self._branch_rows = 0
        self._branch_cut = 0
        self.reward_range = (math.inf, -math.inf)  # of the stored rewards (real and model)

    # -- replay -------------------------------------------------------------------------------
    def __len__(self) -> int:
        return self._size

    def scale_action(self, action: torch.Tensor) -> torch.Tensor:
        """Env-unit actions `[*, a]` to ``[-1, 1]`` (what the networks see)."""
        return 2.0 * (action - self.action_low) / (self.action_high - self.action_low) - 1.0

    def unscale_action(self, action: torch.Tensor) -> torch.Tensor:
        """``[-1, 1]`` actions `[*, a]` to env units (what the dynamics and the task see)."""
        return self.action_low + 0.5 * (action + 1.0) * (self.action_high - self.action_low)

    def _reward(self, obs: torch.Tensor, action: torch.Tensor,
                next_obs: torch.Tensor) -> torch.Tensor:
        """The task's reward `[n]` of transitions `[n, *]` (env-unit ``action``)."""
        return torch.as_tensor(self.task.reward_fn(obs, action, next_obs)).reshape(obs.shape[0])

    def _terminated(self, obs: torch.Tensor, action: torch.Tensor,
                    next_obs: torch.Tensor) -> torch.Tensor:
        """The task's termination, bool `[n]` (all False without a termination function)."""
        n = obs.shape[0]
        if self.task.termination_fn is None:
            return torch.zeros(n, dtype=torch.bool, device=self.device)
        return torch.as_tensor(self.task.termination_fn(obs, action, next_obs)).reshape(n).bool()

    @torch.no_grad()
    def _rows(self, obs: torch.Tensor, action: torch.Tensor,
              next_obs: torch.Tensor) -> dict[str, torch.Tensor]:
        """Replay rows of transitions `[n, *]` with env-unit ``action``: the task's reward and
        termination, the action scaled to ``[-1, 1]``."""
        reward = self._reward(obs, action, next_obs)
        terminated = self._terminated(obs, action, next_obs)
        return {
            "obs": obs, "action": self.scale_action(action), "next_obs": next_obs,
            "reward": reward.to(self.device, torch.float32),
            "terminated": terminated.to(self.device, torch.float32),
        }

    def add(self, obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor, *,
            owe: bool = True) -> None:
        """Store real transitions ``obs [n, o]`` (or ``[o]``), ``action [n, a]``, ``next_obs
        [n, o]``; with ``owe`` each adds ``value_utd`` gradient steps to :attr:`owed_updates`
        and ``value_branches`` model branches to :attr:`owed_branches` (``owe=False`` rebuilds
        the replay of a loaded run)."""
        obs = obs.reshape(-1, self.obs_dim).to(self.device, torch.float32)
        action = action.reshape(-1, self.action_dim).to(self.device, torch.float32)
        next_obs = next_obs.reshape(-1, self.obs_dim).to(self.device, torch.float32)
        n = obs.shape[0]
        rows = self._rows(obs, action, next_obs)
        self._note_rewards(rows["reward"])
        need = self._size + n
        if not self._data or need > self._data["obs"].shape[0]:
            capacity = max(1024, 2 ** math.ceil(math.log2(need)))
            grown = {}
            for key, value in rows.items():
                buf = torch.zeros((capacity, *value.shape[1:]), dtype=value.dtype,
                                  device=self.device)
                if self._data:
                    buf[: self._size] = self._data[key][: self._size]
                grown[key] = buf
            self._data = grown
        for key, value in rows.items():
            self._data[key][self._size : need] = value
        self._size = need
        if owe:
            self.owed_updates += self.config.value_utd * n
            self.owed_branches += self.config.value_branches * n

    # -- model branches -----------------------------------------------------------------------
    def set_dynamics(
        self, dynamics: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None
    ) -> None:
        """The model the branches step through: ``dynamics(obs [N, o], action [N, a]) ->
        next_obs [N, o]`` (env-unit actions; rows may be non-finite, they are cut). PETS gives
        its ensemble, one elite member drawn per row from this learner's generator."""
        self.dynamics = dynamics

    def _branch_action(self, obs: torch.Tensor) -> torch.Tensor:
        """The behaviour of the model branches: actions in ``[-1, 1]`` `[N, a]`."""
        raise NotImplementedError(f"the {self.kind!r} learner has no actor to branch with.")

    def _note_rewards(self, reward: torch.Tensor) -> None:
        if reward.numel():
            lo, hi = self.reward_range
            self.reward_range = (min(lo, float(reward.min())), max(hi, float(reward.max())))

    @property
    def value_range(self) -> tuple[float, float]:
        """``(min(0, min r), max(0, max r)) / (1 - gamma)`` over the rewards stored: every
        discounted return of them lies in this range, however soon its episode terminates
        (hence the 0; ``(0, 0)`` before any reward)."""
        lo, hi = self.reward_range
        if lo > hi:
            return 0.0, 0.0
        return min(0.0, lo) / (1.0 - self.gamma), max(0.0, hi) / (1.0 - self.gamma)

    @property
    def value_bound(self) -> float:
        """``max |r| / (1 - gamma)``: no discounted return of the stored rewards is larger in
        magnitude."""
        return max(abs(v) for v in self.value_range)

    def _clip_bootstrap(self, value: torch.Tensor, bonus: torch.Tensor | None = None
                        ) -> torch.Tensor:
        """Bootstrapped values `[N]` clipped to :attr:`value_range` (with ``value_clip``).

        ``bonus`` `[N]`, SAC's per-step entropy bonus ``-alpha log pi(a'|s')`` of the batch:
        a soft value is a discounted sum of ``r + gamma * bonus``, so the range widens by
        ``gamma * [min(0, min bonus), max(0, max bonus)] / (1 - gamma)``.
        """
        if not self.config.value_clip or self.reward_range[0] > self.reward_range[1]:
            return value
        lo, hi = self.value_range
        if bonus is None or not bonus.numel():
            return value.clamp(lo, hi)
        # tensor bounds: no host sync inside the gradient steps
        scale = self.gamma / (1.0 - self.gamma)
        return value.clamp(lo + scale * bonus.min().clamp(max=0.0),
                           hi + scale * bonus.max().clamp(min=0.0))

    def _push_model_rows(self, rows: dict[str, torch.Tensor]) -> int:
        """Store model rows (the replay's keys) in :attr:`branch_pool` (allocated by the first
        push), their rewards widening :attr:`reward_range` first; returns the rows it refused."""
        self._note_rewards(rows["reward"])
        pool = self.branch_pool
        if pool.capacity == 0:
            pool.resize(self.config.value_branch_capacity)
        return pool.add(rows["obs"], rows["action"], rows["next_obs"], rows["reward"],
                        rows["terminated"])

    def _pool_rows(self) -> dict[str, torch.Tensor]:
        """The pool's filled rows `[size, *]` in storage order, on the CPU, with the replay's
        keys (a checkpoint's ``"pool"``; empty before the first push)."""
        pool = self.branch_pool
        if pool.capacity == 0:
            return {}
        n = pool.size()  # views of the storage, as the pool's rows were always saved
        return {key: getattr(pool, name)[:n].cpu() for key, name in _POOL_KEYS.items()}

    @torch.no_grad()
    def _grow_branches(self) -> None:
        """Roll out the owed model branches into the model pool (needs :meth:`set_dynamics`):
        start states drawn uniformly from the real replay (one ``randint`` from
        :attr:`generator`), then :func:`~torchrl_mbrl.models.branches.rollout_branches` with
        the actor's sampled actions, the task's reward and termination; rows with a
        non-finite prediction are cut (and counted)."""
        if not self.owed_branches or self.dynamics is None or self._size == 0:
            return
        length = self.config.value_branch_length
        # more than the pool holds would be dropped straight away
        n = min(self.owed_branches, -(-self.config.value_branch_capacity // length))
        self.owed_branches = 0
        idx = torch.randint(self._size, (n,), generator=self.generator, device=self.device)
        for out in rollout_branches(
            self._data["obs"][idx], length,
            policy=self._branch_action, model=FunctionModel(self.dynamics),
            termination=self._terminated, generator=self.generator,
            to_env_action=self.unscale_action, reward_fn=self._reward,
        ):
            step = out.step
            self._branch_cut += out.num_nonfinite
            if step.action.shape[0] == 0:
                break
            refused = self._push_model_rows({
                "obs": step.obs, "action": self.scale_action(step.env_action),
                "next_obs": step.next_obs, "reward": step.reward.to(self.device, torch.float32),
                "terminated": step.done.to(self.device, torch.float32),
            })  # type: ignore[dict-item]
            self._branch_rows += step.action.shape[0] - refused
            self._branch_cut += refused

    def _batch(self) -> dict[str, torch.Tensor]:
        """One gradient step's rows: :func:`~torchrl_mbrl.data.pool.real_batch_size` (at least
        one) real rows drawn first and placed first, then the pool's, all from :attr:`generator`."""
        size = self.config.value_batch_size
        n_real = real_batch_size(size, self.config.value_real_ratio, self.branch_pool.size(),
                                 min_real=1)
        idx = torch.randint(self._size, (n_real,), generator=self.generator, device=self.device)
        batch = {k: v[idx] for k, v in self._data.items()}
        if n_real < size:
            model = self.branch_pool.sample(size - n_real, self.generator)
            batch = {key: torch.cat([batch[key], model[name]])  # type: ignore[list-item]
                     for key, name in _POOL_KEYS.items()}
        return batch

    # -- training -----------------------------------------------------------------------------
    def update(self, num_steps: int | None = None) -> int:
        """Take ``num_steps`` gradient steps (default: the owed ones); returns how many ran
        (none without data)."""
        steps = self.owed_updates if num_steps is None else int(num_steps)
        if self._size == 0 or steps <= 0:
            return 0
        self.train()
        self._grow_branches()
        self._prepare_update()
        for _ in range(steps):
            stats = self._gradient_step(self._batch())
            for k, v in stats.items():
                self._stats[k] = self._stats.get(k, 0.0) + v
            self._stat_count += 1
        self.eval()
        self.num_updates += steps
        self.owed_updates = max(0, self.owed_updates - steps)
        return steps

    def _prepare_update(self) -> None:
        """Called once before each :meth:`update`'s gradient steps (no-op by default)."""

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        raise NotImplementedError

    def pop_stats(self) -> dict[str, float]:
        """The mean losses since the last call (``value/critic_loss``, ...), the total
        ``value/updates``, ``value/bound`` (:attr:`value_bound`) and ``value/diverging``;
        an empty dict when no step ran since.

        Warns (``RuntimeWarning``) when the mean value on the batches (``q_mean`` or
        ``v_mean``) lies more than twice :attr:`value_bound` outside :attr:`value_range` (the
        margin leaves room for a network that starts near 0, function approximation and SAC's
        entropy bonus): the value has diverged, and the planner's scores are then dominated by
        it."""
        out = {}
        if self._stat_count:
            out = {f"value/{k}": v / self._stat_count for k, v in self._stats.items()}
            out["value/updates"] = float(self.num_updates)
            out["value/bound"] = self.value_bound
            mean = out.get("value/q_mean", out.get("value/v_mean", 0.0))
            (lo, hi), margin = self.value_range, 2.0 * self.value_bound
            diverging = not (lo - margin <= mean <= hi + margin)
            out["value/diverging"] = float(diverging)
            if diverging:
                r_lo, r_hi = self.reward_range
                warnings.warn(
                    f"the learned terminal value is diverging: its mean on the last batches is "
                    f"{mean:.4g}, while the stored rewards (in [{r_lo:.4g}, {r_hi:.4g}]) give "
                    f"discounted returns in [{lo:.4g}, {hi:.4g}] at value_discount {self.gamma} "
                    f"(warned beyond a margin of {margin:.4g}); the planner's scores are then "
                    "mostly this value. Lower value_utd or value_tau, or plan without it "
                    "(terminal_value='none').",
                    RuntimeWarning, stacklevel=2,
                )
            if self.config.value_branches:
                out["value/branch_rows"] = float(self._branch_rows)
                out["value/branch_nonfinite_cut"] = float(self._branch_cut)
                out["value/model_pool"] = float(self.branch_pool.size())
        self._stats, self._stat_count = {}, 0
        self._branch_rows = self._branch_cut = 0
        return out

    # -- the value ----------------------------------------------------------------------------
    def value(self, obs: torch.Tensor) -> torch.Tensor:
        """``V(obs)`` `[N]` of observations `[N, o]` (float32, with gradient)."""
        raise NotImplementedError

    @torch.no_grad()
    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        """``V(s)`` `[*]` of observations `[*, o]` (on their device; no gradient)."""
        batch = observation.shape[:-1]
        obs = observation.reshape(-1, self.obs_dim).to(self.device, torch.float32)
        return self.value(obs).reshape(batch).to(observation.device)

    # -- persistence --------------------------------------------------------------------------
    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        raise NotImplementedError

    def checkpoint_state(self) -> dict[str, Any]:
        """Weights, target networks, optimiser states, the generator, the counters and the
        model branches' pool (not the real replay: a loaded run rebuilds it from its own data
        with ``add(..., owe=False)``)."""
        return {
            "owed_branches": self.owed_branches,
            "pool": self._pool_rows(),
            "pool_pos": self.branch_pool.pos,
            "kind": self.kind,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "optimizers": {k: o.state_dict() for k, o in self._optimizers().items()},
            "generator": self.generator.get_state(),
            "generator_device": self.device.type,
            "owed_updates": self.owed_updates,
            "num_updates": self.num_updates,
        }

    def load_checkpoint_state(self, state: dict[str, Any]) -> None:
        """Restore :meth:`checkpoint_state` (the generator only on the same device type)."""
        if state["kind"] != self.kind:
            raise ValueError(
                f"a {state['kind']!r} value checkpoint cannot load into {self.kind!r}."
            )
        self.load_state_dict(state["state_dict"])
        for k, opt in self._optimizers().items():
            opt.load_state_dict(state["optimizers"][k])
        if state["generator_device"] == self.device.type:
            self.generator.set_state(state["generator"])
        self.owed_updates = int(state["owed_updates"])
        self.num_updates = int(state["num_updates"])
        self.owed_branches = int(state.get("owed_branches", 0))
        self.branch_pool.resize(0)  # empty, its storage dropped
        pool = state.get("pool") or {}
        if pool and next(iter(pool.values())).shape[0]:
            self._push_model_rows({k: v.to(self.device) for k, v in pool.items()})
            if self.branch_pool.full:  # else the rows were pushed at 0 and pos is their count
                self.branch_pool.pos = int(state["pool_pos"]) % self.branch_pool.capacity


class SACValueLearner(ValueLearner):
    """Soft actor-critic on the loop's real transitions; ``V(s) = min_i Q_i(s, mu(s))``.

    Twin critics ``Q_i(s, a)`` (``a`` scaled to ``[-1, 1]``) with Polyak targets, a
    tanh-Gaussian actor and a learned entropy coefficient (target entropy ``-a``), as in SAC
    (Haarnoja et al., 2018): the critics regress on ``r + gamma (1 - terminated) (min_i
    Q'_i(s', a') - alpha log pi(a'|s'))``, ``a' ~ pi(.|s')``. The planner reads the critics at
    the actor's mean action (no entropy term).

    Examples:
        >>> from torchrl_mbrl.envs import get_task
        >>> task = get_task("Pendulum-v1")
        >>> v = SACValueLearner(task, -2 * torch.ones(1), 2 * torch.ones(1),
        ...                     ValueConfig(value_hidden_sizes=(32,), value_batch_size=8,
        ...                                 value_utd=5), seed=0)
        >>> v.add(torch.randn(20, 3), torch.zeros(20, 1), torch.randn(20, 3))
        >>> v.owed_updates, v.update(), v(torch.zeros(4, 3)).shape
        (100, 100, torch.Size([4]))
    """

    kind: ClassVar[str] = "sac"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        o, a, hidden = self.obs_dim, self.action_dim, self.config.value_hidden_sizes
        dev, gen = self.device, self._init_generator
        self.actor = _mlp(o, 2 * a, hidden, dev, gen)
        self.critics = nn.ModuleList([_mlp(o + a, 1, hidden, dev, gen) for _ in range(2)])
        self.target_critics = nn.ModuleList([_mlp(o + a, 1, hidden, dev, gen) for _ in range(2)])
        self.target_critics.load_state_dict(self.critics.state_dict())
        self.target_critics.requires_grad_(False)
        self.log_alpha = nn.Parameter(torch.zeros((), device=dev))
        self.target_entropy = -float(a)
        lr = self.config.value_lr
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.critic_optimizer = torch.optim.Adam(self.critics.parameters(), lr=lr)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        self.eval()

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_optimizer, "critic": self.critic_optimizer,
                "alpha": self.alpha_optimizer}

    def _dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.actor(obs).chunk(2, dim=-1)
        return mean, log_std.clamp(-20.0, 2.0)

    def _sample(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A reparameterised action in ``[-1, 1]`` `[N, a]` and its log-probability `[N]`."""
        mean, log_std = self._dist(obs)
        std = log_std.exp()
        noise = torch.randn(mean.shape, generator=self.generator, device=self.device)
        pre = mean + std * noise
        action = torch.tanh(pre)
        log_prob = (-0.5 * noise.pow(2) - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)
        # tanh's change of variables, in its stable form: log(1 - tanh(x)^2)
        log_det = 2.0 * (math.log(2.0) - pre - nn.functional.softplus(-2.0 * pre))
        log_prob = log_prob - log_det.sum(-1)
        return action, log_prob

    def _branch_action(self, obs: torch.Tensor) -> torch.Tensor:
        return self._sample(obs)[0]

    def _q(self, critics: nn.ModuleList, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs, action], dim=-1)
        return torch.cat([c(x) for c in critics], dim=-1)  # [N, 2]

    @torch.no_grad()
    def _critic_target(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The soft Bellman targets `[N]`: ``r + gamma (1 - terminated) (min_i Q'_i(s', a') +
        bonus)``, ``a' ~ pi(.|s')``, ``bonus = -alpha log pi(a'|s')``, with the bootstrapped
        ``min_i Q'_i`` clipped (``value_clip``)."""
        nxt = batch["next_obs"]
        next_act, next_logp = self._sample(nxt)
        bonus = -self.log_alpha.exp() * next_logp
        target_q = self._clip_bootstrap(
            self._q(self.target_critics, nxt, next_act).min(-1).values, bonus
        )
        return batch["reward"] + self.gamma * (1.0 - batch["terminated"]) * (target_q + bonus)

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        obs, act = batch["obs"], batch["action"]
        alpha = self.log_alpha.exp().detach()
        target = self._critic_target(batch)
        q = self._q(self.critics, obs, act)
        critic_loss = 0.5 * (q - target[:, None]).pow(2).sum(-1).mean()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()

        new_act, logp = self._sample(obs)
        self.critics.requires_grad_(False)
        actor_loss = (alpha * logp - self._q(self.critics, obs, new_act).min(-1).values).mean()
        self.actor_optimizer.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_optimizer.step()
        self.critics.requires_grad_(True)

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_optimizer.step()
        _polyak(self.target_critics, self.critics, self.config.value_tau)
        return {
            "critic_loss": critic_loss.item(), "actor_loss": actor_loss.item(),
            "alpha": alpha.item(), "q_mean": q.detach().mean().item(),
        }

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        mean, _ = self._dist(obs)
        return self._q(self.critics, obs, torch.tanh(mean)).min(-1).values


class TDValueLearner(ValueLearner):
    """A state-value network fitted by TD(lambda) on the loop's real transitions.

    ``V(s_t)`` regresses on the lambda-return along the stored episode,
    ``G_t = r_t + gamma (1 - d_t) ((1 - lambda) V'(s_{t+1}) + lambda G_{t+1})`` with ``V'`` a
    Polyak target and ``G`` bootstrapped as ``V'(s_{t+1})`` at the last transition of a piece
    of episode that did not terminate (a time limit, a dropped transition, the newest step):
    the discounted value of the behaviour that collected the data (the planner, after its
    random start), with no actor. ``value_lambda=1`` (default) regresses on the discounted
    return to the episode's end, so the value is right after one fit instead of after one
    target update per step of look-ahead; ``0`` is TD(0), ``r + gamma (1 - d) V'(s')``. The
    targets are recomputed with the current target network before each :meth:`update`
    (one pass over the replay).

    Examples:
        >>> from torchrl_mbrl.envs import get_task
        >>> task = get_task("Pendulum-v1")
        >>> v = TDValueLearner(task, -2 * torch.ones(1), 2 * torch.ones(1),
        ...                    ValueConfig(value_hidden_sizes=(32,), value_utd=1), seed=0)
        >>> v.add(torch.randn(20, 3), torch.zeros(20, 1), torch.randn(20, 3))
        >>> v.update(), v(torch.zeros(2, 5, 3)).shape
        (20, torch.Size([2, 5]))
    """

    kind: ClassVar[str] = "td"

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        hidden, dev, gen = self.config.value_hidden_sizes, self.device, self._init_generator
        self.net = _mlp(self.obs_dim, 1, hidden, dev, gen)
        self.target_net = _mlp(self.obs_dim, 1, hidden, dev, gen)
        self.target_net.load_state_dict(self.net.state_dict())
        self.target_net.requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=self.config.value_lr)
        self.eval()

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"value": self.optimizer}

    @torch.no_grad()
    def _prepare_update(self) -> None:
        lam = float(self.config.value_lambda)
        if lam == 0.0:
            self._data.pop("target", None)
            return
        n, d = self._size, self._data
        obs, nxt = d["obs"][:n], d["next_obs"][:n]
        alive = 1.0 - d["terminated"][:n].double()
        boot = self._clip_bootstrap(self.target_net(nxt).squeeze(-1)).double()  # V'(s_{t+1})
        # the last transition of each contiguous piece of episode (or of the replay)
        last = torch.ones(n, dtype=torch.bool, device=self.device)
        if n > 1:
            last[:-1] = (nxt[:-1] != obs[1:]).any(-1)
        last = last | (alive == 0)
        g = self.gamma
        # G_t = c_t + g*lam*(1 - last_t) G_{t+1}, c_t the one-step part of the lambda-return
        c = d["reward"][:n].double() + g * alive * boot * torch.where(last, 1.0, 1.0 - lam)
        # reverse discounted sums within pieces: scale by (g*lam)^(t - start of piece)
        start = torch.zeros(n, dtype=torch.long, device=self.device)
        starts = torch.nonzero(torch.cat([last.new_ones(1), last[:-1]])).squeeze(-1)
        start[starts] = starts
        start = torch.cummax(start, 0).values
        k = (torch.arange(n, device=self.device) - start).double()
        decay = g * lam
        if decay > 0.0:
            w = c * decay**k
            tail = torch.flip(torch.cumsum(torch.flip(w, [0]), 0), [0])  # sum_{j >= t} w_j
            end_of_piece = torch.flip(torch.cummin(torch.flip(
                torch.where(last, torch.arange(n, device=self.device), n), [0]), 0).values, [0])
            after = torch.cat([tail, tail.new_zeros(1)])[end_of_piece + 1]
            target = (tail - after) / decay**k
        else:
            target = c
        buf = torch.zeros(d["obs"].shape[0], device=self.device)
        buf[:n] = target.float()
        d["target"] = buf

    @torch.no_grad()
    def _critic_target(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """The regression targets `[N]`: the TD(lambda) targets :meth:`_prepare_update` stored,
        or (lambda = 0) ``r + gamma (1 - terminated) V'(s')`` with ``V'`` clipped
        (``value_clip``)."""
        if "target" in batch:
            return batch["target"]
        return batch["reward"] + self.gamma * (1.0 - batch["terminated"]) * (
            self._clip_bootstrap(self.target_net(batch["next_obs"]).squeeze(-1))
        )

    def _gradient_step(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        target = self._critic_target(batch)
        v = self.net(batch["obs"]).squeeze(-1)
        loss = 0.5 * (v - target).pow(2).mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        _polyak(self.target_net, self.net, self.config.value_tau)
        return {"critic_loss": loss.item(), "v_mean": v.detach().mean().item()}

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


_LEARNERS: dict[str, type[ValueLearner]] = {"sac": SACValueLearner, "td": TDValueLearner}


def make_value_learner(
    config: ValueConfig,
    task: Task,
    action_low: torch.Tensor,
    action_high: torch.Tensor,
    *,
    device: torch.device | str = "cpu",
    seed: int | None = None,
) -> ValueLearner | None:
    """The learner ``config.terminal_value`` names (``None`` for ``"none"``).

    Examples:
        >>> from torchrl_mbrl.envs import get_task
        >>> make_value_learner(ValueConfig(), get_task("Pendulum-v1"), -2 * torch.ones(1),
        ...                    2 * torch.ones(1)) is None
        True
    """
    if not config.enabled:
        return None
    cls = _LEARNERS[config.terminal_value]
    return cls(task, action_low, action_high, config, device=device, seed=seed)
