"""Model branches: the one batched rollout of a policy through a learned model from real states.

MBPO's model pool, its decision lens and the value learner's branches all roll a policy
through a :class:`~torchrl_mbrl.models.DynamicsModel` from start states sampled from real data:
every branch advances together, one batched policy call and one batched model call per step,
on torch tensors. :func:`branch_step` is one such step; :func:`rollout_branches` runs up to
``length`` of them, either dropping the rows that ended (a model pool keeps the rest) or
keeping every row in place with an ``alive`` mask (returns per start state).

Observations are a tensor ``[N, o]`` or a dict of tensors ``[N, *shape]`` (SB3's ``Dict``
observations); a :class:`BranchObservation` says how they map to the model's flat state.

Examples:
    >>> import torch
    >>> from torchrl_mbrl.models import DynamicsModel
    >>> model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,),
    ...                       learn_reward=True, seed=0)
    >>> start = torch.zeros(5, 3)
    >>> steps = list(rollout_branches(
    ...     start, 4,
    ...     policy=lambda obs: torch.zeros(obs.shape[0], 1),
    ...     model=model,
    ...     termination=lambda obs, action, nxt: torch.zeros(nxt.shape[0], dtype=torch.bool),
    ...     generator=torch.Generator().manual_seed(0),
    ... ))
    >>> len(steps), steps[0].step.next_obs.shape, steps[0].step.reward.shape
    (4, torch.Size([5, 3]), torch.Size([5]))
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "BranchModel",
    "BranchObservation",
    "BranchRows",
    "BranchStep",
    "FlatObservation",
    "FunctionModel",
    "branch_step",
    "num_rows",
    "obs_map",
    "rollout_branches",
    "take_rows",
]

Obs = Tensor | dict[str, Tensor]
Policy = Callable[[Obs], Tensor]
Termination = Callable[[Tensor, Tensor, Tensor], Tensor]
RewardFn = Callable[[Obs, Tensor, Obs], Tensor]


def obs_map(fn: Callable[..., Any], *obs: Any) -> Any:
    """Apply ``fn`` to tensor/array observations, or key by key to dict observations.

    Args:
        fn (callable): called with one tensor per observation given (same key).
        *obs: observations of one layout (all tensors, or all dicts with the same keys).

    Examples:
        >>> obs_map(lambda a, b: a + b, {"x": 1, "y": 2}, {"x": 10, "y": 20})
        {'x': 11, 'y': 22}
    """
    if isinstance(obs[0], dict):
        return {k: fn(*(o[k] for o in obs)) for k in obs[0]}
    return fn(*obs)


def take_rows(obs: Any, idx: Tensor | np.ndarray | int | list[int]) -> Any:
    """Rows ``idx`` of a tensor/array observation, or of each entry of a dict observation.

    Examples:
        >>> take_rows({"x": torch.arange(4)}, [0, 2])
        {'x': tensor([0, 2])}
    """
    if isinstance(obs, dict):
        return {k: v[idx] for k, v in obs.items()}
    return obs[idx]


def num_rows(obs: Obs) -> int:
    """The batch size ``N`` of observations ``[N, ...]`` (a dict's first entry)."""
    first = next(iter(obs.values())) if isinstance(obs, dict) else obs
    return int(first.shape[0])


class BranchObservation(Protocol):
    """How a branch's observations map to the model's flat state and back."""

    def state(self, obs: Obs) -> Tensor:
        """The model's input state ``[N, o]`` of observations ``[N, ...]``."""
        ...

    def full(self, obs: Obs) -> Tensor:
        """The flat vector ``[N, d]`` that the termination function reads."""
        ...

    def next_obs(self, next_state: Tensor, obs: Obs) -> Obs:
        """Observations from a predicted (finite) state ``[N, o]``; ``obs`` holds what the
        model does not predict."""
        ...


class FlatObservation:
    """Observations that are the model's state: a tensor ``[N, o]`` (the default)."""

    def state(self, obs: Obs) -> Tensor:
        assert isinstance(obs, Tensor)
        return obs

    def full(self, obs: Obs) -> Tensor:
        assert isinstance(obs, Tensor)
        return obs

    def next_obs(self, next_state: Tensor, obs: Obs) -> Obs:
        return next_state


class BranchModel(Protocol):
    """What a branch needs of a dynamics model (:class:`~torchrl_mbrl.models.DynamicsModel`'s
    :meth:`~torchrl_mbrl.models.DynamicsModel.sample`)."""

    def sample(
        self,
        obs: Tensor,
        action: Tensor,
        member: Tensor | None = None,
        *,
        propagation: str = ...,
        generator: torch.Generator | None = ...,
        allow_nonfinite: bool = ...,
    ) -> tuple[Tensor, Tensor | None, Tensor]: ...


class FunctionModel:
    """A :class:`BranchModel` from a function ``dynamics(obs [n, o], action [n, a]) -> next_obs``
    (no learned reward: pass ``reward_fn=`` to :func:`branch_step`).

    The function draws its own randomness (``generator`` is not passed on); its output is
    reshaped to ``[n, o]`` on ``obs``'s device and may hold NaN/inf (those rows are cut).

    Args:
        dynamics (callable): ``(obs [n, o], action [n, a]) -> next_obs [n, o]`` (env units).

    Examples:
        >>> model = FunctionModel(lambda obs, action: obs + action)
        >>> nxt, reward, member = model.sample(torch.zeros(2, 1), torch.ones(2, 1))
        >>> nxt.tolist(), reward, member.shape
        ([[1.0], [1.0]], None, torch.Size([0]))
    """

    def __init__(self, dynamics: Callable[[Tensor, Tensor], Tensor]) -> None:
        self.dynamics = dynamics

    def sample(
        self,
        obs: Tensor,
        action: Tensor,
        member: Tensor | None = None,
        *,
        propagation: str = "ts1",
        generator: torch.Generator | None = None,
        allow_nonfinite: bool = True,
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """``(next_obs [n, o], None, an empty member tensor)``; the keywords are ignored."""
        nxt = self.dynamics(obs, action).reshape(-1, obs.shape[-1]).to(obs.device)
        return nxt, None, torch.empty(0, dtype=torch.long, device=obs.device)


class BranchStep(NamedTuple):
    """One model step of ``n`` branches.

    Attributes:
        obs: the observations the step started from, ``[n, ...]``.
        action (Tensor): the policy's actions ``[n, a]``, in its own scale.
        env_action (Tensor): the same actions in env units ``[n, a]`` (what the model saw).
        state (Tensor): the model's input state ``[n, o]``.
        next_obs: the predicted next observations ``[n, ...]`` (zeros where not ``finite``).
        reward (Tensor): ``[n]``.
        done (Tensor): the termination function's verdict, bool ``[n]``.
        finite (Tensor): bool ``[n]``, False where the prediction or the reward is NaN/inf.
    """

    obs: Obs
    action: Tensor
    env_action: Tensor
    state: Tensor
    next_obs: Obs
    reward: Tensor
    done: Tensor
    finite: Tensor

    def rows(self, idx: Tensor) -> BranchStep:
        """The step restricted to rows ``idx``."""
        return BranchStep(*(take_rows(field, idx) for field in self))


class BranchRows(NamedTuple):
    """What :func:`rollout_branches` yields per step.

    Attributes:
        step (BranchStep): the step; with ``drop_ended=True`` only the rows kept (finite and
            accepted), else every row.
        alive (Tensor or None): ``drop_ended=False`` only: bool ``[N]``, the rows whose branch
            is still running through this step's transition (not ended before, finite and
            accepted now).
        num_nonfinite (int): rows of this step cut for a non-finite prediction or reward.
        num_rejected (int): finite rows of this step that ``accept`` refused.
    """

    step: BranchStep
    alive: Tensor | None
    num_nonfinite: int
    num_rejected: int


def branch_step(
    obs: Obs,
    *,
    policy: Policy,
    model: BranchModel,
    termination: Termination,
    generator: torch.Generator | None = None,
    to_env_action: Callable[[Tensor], Tensor] | None = None,
    observation: BranchObservation | None = None,
    reward_fn: RewardFn | None = None,
    propagation: str = "ts1",
) -> BranchStep:
    """One model step of the branches at ``obs`` under ``policy``.

    The policy is called first (it may draw from torch's global generator, as SB3's do), then
    the model samples the next state with ``propagation`` (default ``"ts1"``: a fresh elite
    member per row, MBPO's model sampling) from ``generator``; a non-finite prediction is
    kept as zeros and flagged in ``finite``. The reward is ``reward_fn(obs, env_action,
    next_obs)`` when given (e.g. a goal env's ``compute_reward``), else the model's learned
    reward; ``done`` is ``termination(full(obs), env_action, full(next_obs))``.

    Args:
        obs: observations ``[n, ...]`` (a tensor, or a dict of them with ``observation``).

    Keyword Args:
        policy (callable): ``obs -> action [n, a]`` in the policy's scale.
        model (BranchModel): the dynamics model (``sample(state, action, propagation=,
            generator=, allow_nonfinite=True) -> (next_state, reward or None, member)``).
        termination (callable): ``(obs [n, d], action [n, a], next_obs [n, d]) -> bool [n]``
            on :meth:`BranchObservation.full` vectors, env-unit actions.
        generator (torch.Generator, optional): the model's member and noise draws.
        to_env_action (callable, optional): policy scale -> env units (default: identity).
        observation (BranchObservation, optional): the observations' layout (default
            :class:`FlatObservation`).
        reward_fn (callable, optional): the reward of a transition; default: the model's.
        propagation (str): the model's propagation mode (default ``"ts1"``).

    Returns:
        BranchStep: every row of the step.

    Raises:
        ValueError: the model predicts no reward and no ``reward_fn`` is given.
    """
    layout = FlatObservation() if observation is None else observation
    action = policy(obs)
    env_action = action if to_env_action is None else to_env_action(action)
    state = layout.state(obs)
    next_state, reward, _ = model.sample(
        state, env_action, propagation=propagation, generator=generator, allow_nonfinite=True
    )
    finite = torch.isfinite(next_state).all(-1)
    next_obs = layout.next_obs(torch.nan_to_num(next_state), obs)
    if reward_fn is not None:
        reward = reward_fn(obs, env_action, next_obs)
    elif reward is None:
        raise ValueError(
            "the dynamics model predicts no reward: build it with learn_reward=True, or pass "
            "reward_fn=."
        )
    reward = reward.reshape(-1)
    finite &= torch.isfinite(reward)
    done = termination(layout.full(obs), env_action, layout.full(next_obs))
    return BranchStep(
        obs, action, env_action, state, next_obs, reward, done.reshape(-1).to(torch.bool), finite
    )


def rollout_branches(
    start: Obs,
    length: int,
    *,
    policy: Policy,
    model: BranchModel,
    termination: Termination,
    generator: torch.Generator | None = None,
    to_env_action: Callable[[Tensor], Tensor] | None = None,
    observation: BranchObservation | None = None,
    reward_fn: RewardFn | None = None,
    propagation: str = "ts1",
    accept: Callable[[Tensor, Tensor], Tensor] | None = None,
    drop_ended: bool = True,
) -> Iterator[BranchRows]:
    """Roll ``policy`` through ``model`` for up to ``length`` steps from ``start``.

    A branch ends where the termination function says so, and where a step's prediction or
    reward is non-finite, or ``accept`` refuses the step: those transitions are not kept.

    - ``drop_ended=True`` (a model pool's rollout): each step yields only the rows kept, and
      the next step starts from those of them that did not terminate; the rollout stops early
      when no row is left.
    - ``drop_ended=False`` (returns per start state): every row is stepped at every step (its
      ``N`` rows stay in place, so row ``i`` is always start ``i``) and ``alive`` marks the
      rows still running; the rollout stops early when none is.

    Keyword arguments as :func:`branch_step`, and:

    Args:
        start: start observations ``[N, ...]`` (typically real states from a replay buffer).
        length (int): the most steps of a branch.

    Keyword Args:
        accept (callable, optional): ``(state [n, o], env_action [n, a]) -> bool [n]``: where
            False, the step is not kept and the branch ends (e.g. MBPO's disagreement stop).
        drop_ended (bool): as above (default True).

    Yields:
        BranchRows: one per step run.
    """
    kwargs = dict(
        policy=policy, model=model, termination=termination, generator=generator,
        to_env_action=to_env_action, observation=observation, reward_fn=reward_fn,
        propagation=propagation,
    )  # fmt: skip
    obs = start
    alive = None if drop_ended else torch.ones(num_rows(start), dtype=torch.bool)
    for _ in range(int(length)):
        if alive is None and num_rows(obs) == 0:
            break
        if alive is not None and not bool(alive.any()):
            break
        step = branch_step(obs, **kwargs)  # type: ignore[arg-type]
        keep = step.finite.clone()
        num_nonfinite, num_rejected = int((~step.finite).sum()), 0
        if accept is not None:
            accepted = accept(step.state, step.env_action)
            num_rejected = int((step.finite & ~accepted).sum())
            keep &= accepted
        if alive is not None:
            alive = alive.to(keep.device) & keep
            yield BranchRows(step, alive, num_nonfinite, num_rejected)
            alive = alive & ~step.done
            obs = step.next_obs
            continue
        if not bool(keep.all()):
            step = step.rows(keep.nonzero().reshape(-1))
        yield BranchRows(step, None, num_nonfinite, num_rejected)
        obs = take_rows(step.next_obs, (~step.done).nonzero().reshape(-1))
