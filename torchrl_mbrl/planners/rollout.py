"""The particle rollout of PETS: action sequences pushed through a model env, particle by particle.

One implementation, two paths. Over a bare :class:`~torchrl_mbrl.envs.ModelEnv` (or any env
with its ``step_tensors``/``elite_ids`` interface, :class:`TensorStepEnv`) the particles are
plain tensors stepped with ``step_tensors`` (the fast path). Over a ``TransformedEnv`` with a
transform stacked on the model env, or over any other TorchRL env, they are rows of a
tensordict stepped with ``env.reset``/``env.step``, so every transform acts on them as on any
rollout (the tensordict path). :class:`~torchrl_mbrl.planners.PETSPlanner` scores candidates,
counts model rows and replays its chosen plan (:meth:`PETSPlanner.evaluate_plan`) through it.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.data import Bounded
from torchrl.envs import Compose, TransformedEnv
from torchrl.envs.utils import step_mdp

if TYPE_CHECKING:
    from torchrl.envs import EnvBase

__all__ = [
    "EnsembleMembers",
    "NominalStepEnv",
    "ParticleRollout",
    "ParticleRolloutResult",
    "PlanEvaluation",
    "PropagatingEnv",
    "TensorStepEnv",
    "TerminalValue",
    "terminal_values",
    "unwrap_transforms",
]

#: A value of the states at the horizon: ``[N, o] -> [N]`` (or ``[N, 1]``), or a
#: ``TensorDictModule`` reading its first ``in_key`` and writing its first ``out_key``.
TerminalValue = Callable[[torch.Tensor], torch.Tensor] | TensorDictModuleBase


@runtime_checkable
class TensorStepEnv(Protocol):
    """A model env that steps particles without tensordicts (the fast path).

    :class:`~torchrl_mbrl.envs.ModelEnv` is one. ``step_tensors`` returns ``(next_obs [..., o],
    reward [...], terminated bool [...], member [...])``; rows already ``done`` keep their
    state and get reward 0. ``generator`` is passed only when the caller gives one.
    """

    def step_tensors(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        member: torch.Tensor,
        done: torch.Tensor | None = None,
        *,
        propagation: str | None = None,
        dtype: torch.dtype | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]: ...


@runtime_checkable
class EnsembleMembers(Protocol):
    """A model env whose particles are propagated by ensemble members (long ``[E_elite]`` ids)."""

    @property
    def elite_ids(self) -> torch.Tensor: ...


@runtime_checkable
class NominalStepEnv(Protocol):
    """A model env that steps the elites' mean prediction and reports their disagreement.

    ``nominal_step(obs, action, done, *, dtype)`` returns ``(next_obs [..., o], reward [...],
    terminated bool [...], disagreement [...])`` (see :meth:`ModelEnv.nominal_step`).
    """

    def nominal_step(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        done: torch.Tensor | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]: ...


@runtime_checkable
class PropagatingEnv(Protocol):
    """A model env stepped with a fixed particle propagation (``"tsinf"``, ``"ts1"``, ...)."""

    propagation: str


def unwrap_transforms(env: EnvBase) -> tuple[EnvBase, bool]:
    """``(the env under every TransformedEnv layer, whether a transform is stacked on it)``.

    An empty ``Compose`` does not count as a transform.
    """
    stacked = False
    while isinstance(env, TransformedEnv):
        empty = isinstance(env.transform, Compose) and len(env.transform) == 0
        stacked = stacked or not empty
        env = env.base_env
    return env, stacked


def terminal_values(fn: TerminalValue, state: torch.Tensor) -> torch.Tensor:
    """``V(state)`` `[N]` float32 of states `[N, o]`, checked for its shape.

    Examples:
        >>> terminal_values(lambda s: s.sum(-1, keepdim=True), torch.ones(4, 3))
        tensor([3., 3., 3., 3.])
    """
    if isinstance(fn, TensorDictModuleBase):
        td = TensorDict({fn.in_keys[0]: state}, batch_size=state.shape[:1])
        value = fn(td).get(fn.out_keys[0])
    else:
        value = fn(state)
    value = torch.as_tensor(value)
    if value.shape == (*state.shape[:1], 1):
        value = value.squeeze(-1)
    if value.shape != state.shape[:1]:
        raise ValueError(
            f"terminal_value mapped states {tuple(state.shape)} to {tuple(value.shape)}; "
            f"it must return [N] or [N, 1] values for [N, o] states."
        )
    return value.to(state.device, torch.float32)


@dataclasses.dataclass
class ParticleRolloutResult:
    """What :meth:`ParticleRollout.__call__` returns; rows are ``(B, N, P)``.

    Attributes:
        returns (Tensor): `[B, N, P]` float32 ``sum_t discount**t r_t`` over the horizon,
            up to and including each particle's first done step (without the terminal
            value).
        members (Tensor): long `[P]` each particle's starting member (TS∞: its member).
        final_state (Tensor): `[B, N, P, o]` the particles' states at the horizon.
        done (Tensor): bool `[B, N, P]`, whether the particle is done by the horizon.
        model_rows (int): rows pushed through the model (particle-steps, plus ``E_elite``
            per nominal step).
        terminal (Tensor, optional): `[B, N, P]` float32 ``discount**H V(s_H)`` (0 for the
            particles done inside the horizon) when a ``terminal_value`` is given; a
            particle's score is ``returns + terminal``.
        disagreement (Tensor, optional): `[B, N]` the summed next-state disagreement along
            each candidate's nominal trajectory (``nominal=True``).
        states (Tensor, optional): `[B, N, P, H + 1, o]` every state (``record=True``);
            ``states[..., 0, :]`` is the start.
        rewards (Tensor, optional): `[B, N, P, H]` float32 undiscounted rewards, 0 after the
            first done step (``record=True``).
        dones (Tensor, optional): bool `[B, N, P, H]`, done after step ``t`` (``record=True``).
    """

    returns: torch.Tensor
    members: torch.Tensor
    final_state: torch.Tensor
    done: torch.Tensor
    model_rows: int
    terminal: torch.Tensor | None = None
    disagreement: torch.Tensor | None = None
    states: torch.Tensor | None = None
    rewards: torch.Tensor | None = None
    dones: torch.Tensor | None = None


@dataclasses.dataclass
class PlanEvaluation:
    """The chosen plan rolled out by the planner's particles (:meth:`PETSPlanner.evaluate_plan`).

    Attributes:
        actions (Tensor): `[B, H, A]` the plan in the env's units (``actions[:, 0]`` is the
            action the planner emitted).
        states (Tensor): `[B, P, H + 1, o]` particle states; ``states[:, :, 0]`` is the start.
        rewards (Tensor): `[B, P, H]` float32 task rewards along each particle (0 after its
            first done step; NaN where the model produced a non-finite state).
        done (Tensor): bool `[B, P, H]`, whether the particle is done after step ``t``.
        members (Tensor): long `[P]` each particle's starting member (TS∞: its member).
    """

    actions: torch.Tensor
    states: torch.Tensor
    rewards: torch.Tensor
    done: torch.Tensor
    members: torch.Tensor

    @property
    def first_reward(self) -> torch.Tensor:
        """`[B]` the particles' mean predicted reward of the first (executed) action, over
        the particles whose first step is finite (NaN if none is)."""
        return self.rewards[:, :, 0].nanmean(dim=1)

    @property
    def predicted_return(self) -> torch.Tensor:
        """`[B]` the plan's particle-mean return over the horizon (non-finite particles
        left out)."""
        return self.rewards.sum(-1).nanmean(dim=1)


class ParticleRollout:
    """Rolls ``[B, N, H, A]`` action sequences out with ``num_particles`` particles each.

    Every one of the ``B x N`` sequences gets ``P = num_particles`` particles started at its
    row's state; all ``B x N x P`` particles advance in one batched call per time step. A
    particle stops accruing reward after its first ``done`` step (that step's reward still
    counts). Particles are spread evenly over the model env's elite members, rotated by a
    random offset per call, the same split for every candidate (common random numbers).

    The path is chosen once, from the env: ``"step_tensors"`` for a bare
    :class:`TensorStepEnv` (e.g. :class:`~torchrl_mbrl.envs.ModelEnv`, with any
    ``batch_size``: observation batches are flattened into the particle rows), ``"rollout"``
    otherwise (``env.reset`` then ``env.step``, no auto-resets; it needs ``batch_size=()``,
    since TorchRL steps a batch-sized env only with tensordicts of exactly that batch size).

    Args:
        env (EnvBase): the model env, with a bounded ``action_spec`` (the same bounds on
            every row of its batch) and ``model_observation_key`` in its observation spec.

    Keyword Args:
        num_particles (int): ``P``, ``>= 1``.
        model_observation_key (NestedKey): the env's observation/state key.
        action_key (NestedKey): where the env reads its action.

    Attributes:
        path (str): ``"step_tensors"`` or ``"rollout"``.
        base_env (EnvBase): the env under any ``TransformedEnv`` layers.
        has_members (bool): whether particles carry ensemble members.
        obs_dim, obs_dtype, action_dim, action_dtype: of the env's specs.
        action_low, action_high (Tensor): `[A]` float32 bounds of one env row.
        action_spec (Bounded): the bounds of one row (for any input batch shape).

    Examples:
        >>> from torchrl_mbrl.envs import ModelEnv, get_task
        >>> from torchrl_mbrl.models import DynamicsModel
        >>> task = get_task("Pendulum-v1")
        >>> model = DynamicsModel(3, 1, task=task, num_members=3, num_elites=2,
        ...                       hidden_sizes=(16,), seed=0)
        >>> rollout = ParticleRollout(ModelEnv(model, task, action_low=-2.0, action_high=2.0,
        ...                                    seed=0), num_particles=4)
        >>> out = rollout(torch.zeros(1, 3), torch.zeros(1, 6, 5, 1), propagation="tsinf",
        ...               generator=torch.Generator().manual_seed(0))
        >>> rollout.path, out.returns.shape, out.members.tolist(), out.model_rows
        ('step_tensors', torch.Size([1, 6, 4]), [2, 0, 1, 2], 120)
    """

    def __init__(
        self,
        env: EnvBase,
        *,
        num_particles: int,
        model_observation_key: Any = "observation",
        action_key: Any = "action",
    ) -> None:
        spec = env.action_spec
        if not isinstance(spec, Bounded):
            raise ValueError(
                "PETSPlanner needs bounded actions (a torchrl Bounded action_spec); got "
                f"{type(spec).__name__}. Build the ModelEnv with action_low/action_high."
            )
        if num_particles < 1:
            raise ValueError(f"num_particles must be >= 1, got {num_particles}.")
        self.env = env
        self.num_particles = int(num_particles)
        self.model_observation_key = model_observation_key
        self.action_key = action_key
        # The fast path calls step_tensors of the env itself, never of an env under transforms.
        self.base_env, stacked = unwrap_transforms(env)
        fast = not stacked and isinstance(self.base_env, TensorStepEnv)
        self.path = "step_tensors" if fast else "rollout"
        if fast and not isinstance(self.base_env, EnsembleMembers):
            raise ValueError(
                "model_env.step_tensors needs an elite_ids attribute (the ensemble members that "
                "propagate particles); torchrl_mbrl.envs.ModelEnv provides it."
            )
        self.has_members = isinstance(self.base_env, EnsembleMembers) and (
            fast or "member" in self.base_env.state_spec.keys()
        )
        if not fast and tuple(env.batch_size) != ():
            raise ValueError(
                f"planning through {type(env).__name__} adds candidates x particles as "
                f"a batch dim, but the env has batch_size={tuple(env.batch_size)} (TorchRL "
                "steps such an env only with tensordicts of exactly that batch size); build "
                "the ModelEnv with batch_size=() (any observation batch still works)."
            )
        self.device = torch.device(env.device) if env.device is not None else None
        # Bounds of one env row: a batch-sized model env repeats them over its batch dims.
        self.action_dim = int(spec.shape[-1])
        low = spec.space.low.expand(spec.shape).reshape(-1, self.action_dim)
        high = spec.space.high.expand(spec.shape).reshape(-1, self.action_dim)
        if not (bool((low == low[:1]).all()) and bool((high == high[:1]).all())):
            raise ValueError(
                "PETSPlanner needs the same action bounds on every row of the model env's batch."
            )
        low, high = low[0], high[0]
        if not (torch.isfinite(low).all() and torch.isfinite(high).all() and (high > low).all()):
            raise ValueError(f"action bounds must be finite with high > low, got {low}, {high}.")
        self.action_dtype = spec.dtype
        self.action_spec = Bounded(low, high, (self.action_dim,), device=spec.device,
                                   dtype=spec.dtype)
        obs_spec = env.observation_spec.get(model_observation_key, None)
        if obs_spec is None:
            raise ValueError(
                f"the model env has no observation {model_observation_key!r} (its keys: "
                f"{list(env.observation_spec.keys(True, True))}); pass "
                "model_observation_key=<its key> (observation_key names the real env's key)."
            )
        self.obs_dtype = obs_spec.dtype
        self.obs_dim = int(obs_spec.shape[-1])
        self.action_low = low.to(self.device, torch.float32)
        self.action_high = high.to(self.device, torch.float32)

    @property
    def fast(self) -> bool:
        """Whether the particles are stepped with ``step_tensors`` (``path == "step_tensors"``)."""
        return self.path == "step_tensors"

    @property
    def supports_nominal(self) -> bool:
        """Whether nominal (elite-mean) trajectories can be stepped: the fast path over a
        :class:`NominalStepEnv`."""
        return self.fast and isinstance(self.base_env, NominalStepEnv)

    def check_propagation(self, propagation: str) -> None:
        """Refuse a planner propagation that the env's own steps would not follow (the
        tensordict path steps the model env with the propagation it was built with)."""
        base = self.base_env
        env_propagation = base.propagation if isinstance(base, PropagatingEnv) else None
        if not self.fast and env_propagation not in (None, propagation):
            raise ValueError(
                f"planning through {type(self.env).__name__} steps the ModelEnv with its own "
                f"propagation={env_propagation!r}, but the planner was given "
                f"propagation={propagation!r}; build the ModelEnv with "
                f"propagation={propagation!r} (or plan on the bare ModelEnv)."
            )

    def elite_ids(self) -> torch.Tensor:
        """Long `[E_elite]`: the members particles are spread over (``[0]`` without an
        ensemble)."""
        if not self.has_members:
            return torch.zeros(1, dtype=torch.long, device=self.device)
        return self.base_env.elite_ids.to(self.device, torch.long)

    def initial_members(
        self, n_rows: int, generator: torch.Generator | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Member id per particle row for ``n_rows = B * N * P`` rows, and the ``[P]`` ids.

        One draw from ``generator``: the offset of the even split over the elites.
        """
        elites = self.elite_ids()
        offset = int(torch.randint(elites.numel(), (1,), generator=generator).item())
        per_particle = elites[
            (torch.arange(self.num_particles, device=elites.device) + offset) % elites.numel()
        ]
        return per_particle.repeat(n_rows // self.num_particles), per_particle

    def autocast(self, dtype: torch.dtype | None) -> contextlib.AbstractContextManager:
        """``torch.autocast`` to ``dtype`` on the env's device (a no-op for ``None``)."""
        if dtype is None:
            return contextlib.nullcontext()
        device_type = self.device.type if self.device is not None else "cpu"
        return torch.autocast(device_type, dtype=dtype)

    def __call__(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        *,
        propagation: str,
        generator: torch.Generator | None,
        dtype: torch.dtype | None = None,
        discount: float = 1.0,
        terminal_value: TerminalValue | None = None,
        model_generator: torch.Generator | None = None,
        batch_shape: torch.Size | None = None,
        nominal: bool = False,
        record: bool = False,
    ) -> ParticleRolloutResult:
        """Roll ``actions`` out from ``obs``.

        Args:
            obs (Tensor): `[B, o]` start states (the env's observation dtype).
            actions (Tensor): `[B, N, H, A]` in the env's units.

        Keyword Args:
            propagation (str): the fast path's ``step_tensors(..., propagation=)`` (the
                tensordict path steps the env with its own; see :meth:`check_propagation`).
            generator (torch.Generator, optional): the members' offset draw.
            dtype (torch.dtype, optional): compute dtype of the model (``step_tensors(...,
                dtype=)``; ``torch.autocast`` on the tensordict path).
            discount (float): ``gamma`` of the returns.
            terminal_value (TerminalValue, optional): ``V`` of the states at the horizon
                (see :attr:`ParticleRolloutResult.terminal`).
            model_generator (torch.Generator, optional): the fast path's model draws
                (default: the env's own stream).
            batch_shape (torch.Size, optional): the tensordict path's leading dims whose
                product is ``B`` (default ``[B]``).
            nominal (bool): also step each candidate's nominal trajectory and sum its
                disagreement (fast path over a :class:`NominalStepEnv`).
            record (bool): keep every step's states, rewards and done flags (fast path).
        """
        if self.fast:
            out = self._step_tensors(
                obs, actions, propagation=propagation, generator=generator, dtype=dtype,
                discount=discount, model_generator=model_generator, nominal=nominal,
                record=record,
            )
        elif nominal or record:
            raise ValueError(
                "nominal trajectories and recorded rollouts step the model env with "
                "step_tensors; plan on a bare torchrl_mbrl.envs.ModelEnv (no transforms "
                "stacked on it)."
            )
        else:
            out = self._tensordict(
                obs, actions, generator=generator, dtype=dtype, discount=discount,
                batch_shape=obs.shape[:1] if batch_shape is None else batch_shape,
            )
        if terminal_value is not None:
            # Terminated particles get nothing (their state after the terminal step is not a
            # state the value knows).
            rows, h = out.returns.numel(), actions.shape[2]
            value = terminal_values(terminal_value, out.final_state.reshape(rows, -1).float())
            value = value * discount**h
            value = torch.where(out.done.reshape(rows), torch.zeros_like(value), value)
            out.terminal = value.view(out.returns.shape)
        return out

    def _step_tensors(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        *,
        propagation: str,
        generator: torch.Generator | None,
        dtype: torch.dtype | None,
        discount: float,
        model_generator: torch.Generator | None,
        nominal: bool,
        record: bool,
    ) -> ParticleRolloutResult:
        b, n, h, a = actions.shape
        p = self.num_particles
        rows = b * n * p
        env = self.base_env
        state = obs[:, None, None, :].expand(b, n, p, obs.shape[-1]).reshape(rows, -1)
        member, particle_members = self.initial_members(rows, generator)
        done = torch.zeros(rows, dtype=torch.bool, device=obs.device)
        returns = torch.zeros(rows, dtype=torch.float32, device=obs.device)
        act = actions.to(self.obs_dtype)
        # A third-party env's step_tensors need not take a generator: pass one only if given.
        draws = {} if model_generator is None else {"generator": model_generator}
        penalty = None
        if nominal:
            nominal_state = obs[:, None, :].expand(b, n, obs.shape[-1]).reshape(b * n, -1)
            nominal_done = torch.zeros(b * n, dtype=torch.bool, device=obs.device)
            penalty = torch.zeros(b * n, dtype=torch.float32, device=obs.device)
        states, rewards, dones = [state], [], []
        for t in range(h):
            step_action = act[:, :, None, t, :].expand(b, n, p, a).reshape(rows, a)
            state, reward, terminated, member = env.step_tensors(
                state, step_action, member, done, propagation=propagation, dtype=dtype, **draws
            )
            reward = reward.reshape(rows).float()
            if record:
                rewards.append(torch.where(done, torch.zeros_like(reward), reward))
            if discount != 1.0:
                reward = reward * discount**t
            # Dead particles add nothing (also if the model returned NaN for them).
            returns = returns + torch.where(done, torch.zeros_like(reward), reward)
            done = done | terminated.reshape(rows).to(torch.bool)
            state = state.to(self.obs_dtype)
            if record:
                states.append(state)
                dones.append(done)
            if penalty is not None:
                nominal_state, _, term, spread = env.nominal_step(
                    nominal_state, act[:, :, t, :].reshape(b * n, a), nominal_done, dtype=dtype
                )
                penalty = penalty + spread.reshape(b * n).float()
                nominal_done = nominal_done | term.reshape(b * n).to(torch.bool)
                nominal_state = nominal_state.to(self.obs_dtype)
        model_rows = rows * h
        if penalty is not None:
            model_rows += b * n * h * self.elite_ids().numel()
            penalty = penalty.view(b, n)
        result = ParticleRolloutResult(
            returns=returns.view(b, n, p),
            members=particle_members,
            final_state=state.view(b, n, p, -1),
            done=done.view(b, n, p),
            model_rows=model_rows,
            disagreement=penalty,
        )
        if record:
            result.states = torch.stack(states, 1).view(b, n, p, h + 1, -1)
            result.rewards = torch.stack(rewards, 1).view(b, n, p, h)
            result.dones = torch.stack(dones, 1).view(b, n, p, h)
        return result

    def _tensordict(
        self,
        obs: torch.Tensor,
        actions: torch.Tensor,
        *,
        generator: torch.Generator | None,
        dtype: torch.dtype | None,
        discount: float,
        batch_shape: torch.Size,
    ) -> ParticleRolloutResult:
        # Reset and step the (transformed) env itself, so that every transform acts on the
        # particles as it would on any rollout. No auto-resets (a TransformedEnv's rollout
        # would restart done rows): returns stop at the first done.
        b, n, h, a = actions.shape
        p = self.num_particles
        rows = b * n * p
        env = self.env
        if env.batch_locked:
            raise ValueError(
                f"{type(env).__name__} is batch-locked: candidates x particles cannot be added "
                "as a batch dim. Plan on a ModelEnv (never batch-locked)."
            )
        lead = (*batch_shape, n * p)
        start = obs[:, None, :].expand(b, n * p, self.obs_dim).reshape(*lead, self.obs_dim)
        td = TensorDict({self.model_observation_key: start}, batch_size=lead,
                        device=self.device)
        member, particle_members = self.initial_members(rows, generator)
        if self.has_members:
            td.set("member", member.reshape(lead))
        # Every other declared state entry (e.g. RewardSum's episode_reward) starts at zero
        # with the particles' batch: some transforms would otherwise build it at the env's
        # batch size in reset, which an unbatched env does not have.
        for key, spec in env.state_spec.items(True, True):
            if key not in td.keys(True, True):
                td.set(key, spec.zero(torch.Size(lead)))
        act = actions[:, :, None].expand(b, n, p, h, a).reshape(*lead, h, a).to(self.action_dtype)
        returns = torch.zeros(rows, dtype=torch.float32, device=self.device)
        done = torch.zeros(rows, dtype=torch.bool, device=self.device)
        with self.autocast(dtype):
            td = env.reset(td)
            for t in range(h):
                td.set(self.action_key, act[..., t, :])
                td = env.step(td)
                reward = td.get(("next", env.reward_key)).reshape(rows).float()
                if discount != 1.0:
                    reward = reward * discount**t
                # A particle's reward counts up to and including its first done step.
                returns = returns + torch.where(done, torch.zeros_like(reward), reward)
                for key in env.done_keys:
                    done = done | td.get(("next", key)).reshape(rows).to(torch.bool)
                td = step_mdp(td, reward_keys=env.reward_keys, done_keys=env.done_keys,
                              action_keys=env.action_keys)
        state = td.get(self.model_observation_key).reshape(rows, -1)
        return ParticleRolloutResult(
            returns=returns.view(b, n, p),
            members=particle_members,
            final_state=state.view(b, n, p, -1),
            done=done.view(b, n, p),
            model_rows=rows * h,
        )
