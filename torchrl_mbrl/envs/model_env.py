"""A TorchRL environment that steps a learned :class:`~torchrl_mbrl.models.DynamicsModel`.

:class:`ModelEnv` is what PETS plans in: a ``ModelBasedEnvBase`` whose transitions are
sampled from the ensemble, scored with the task's known reward and flagged with the task's
termination function. The ensemble member of every particle is env state (key ``"member"``),
so TS∞ keeps it across a rollout and TS1 redraws it each step.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

if TYPE_CHECKING:
    from torchrl_mbrl.envs.tasks import Task
    from torchrl_mbrl.models.dynamics import DynamicsModel

__all__ = ["ModelEnv"]

_PROPAGATIONS = ("ts1", "tsinf", "expectation")


class ModelEnv(ModelBasedEnvBase):
    """Imagined environment over a learned dynamics model and a task's known reward.

    Keys: ``"observation"`` `[*bs, o]` (float32), ``"member"`` long `[*bs]` (the ensemble
    member of each particle, carried as state), ``"action"`` `[*bs, a]`,
    ``("next", "reward")`` `[*bs, 1]`, ``("next", "terminated")`` and ``("next", "done")`` bool
    `[*bs, 1]`. The env is not batch-locked: any leading batch (e.g. candidates x particles)
    works, as long as the tensordict carries ``"observation"``.

    :meth:`reset` keeps a given ``td["observation"]`` (or draws one from ``initial_obs_fn``)
    and assigns members to the rows. Planners call ``rollout(..., auto_reset=False,
    break_when_any_done=False, tensordict=reset_td)``. A terminated row stays terminated: its
    observation is frozen and its reward is 0 from then on; the env never auto-resets
    (:meth:`maybe_reset` is a no-op).

    Args:
        dynamics_model (DynamicsModel): the learned model (already fitted for useful rollouts).
        task (Task): reward and termination functions; dims must match the model.

    Keyword Args:
        action_low, action_high (float or Tensor): action bounds `[a]` (actions are clamped).
        propagation (str): ``"tsinf"`` (default), ``"ts1"`` or ``"expectation"``.
        batch_size (Sequence[int]): nominal batch size of the specs (default ``()``).
        device: defaults to the model's device.
        seed (int, optional): seeds this env's generator (member draws and transition noise).
        initial_obs_fn (Callable, optional): ``batch_shape -> obs [*batch_shape, o]`` used by
            :meth:`reset` when the tensordict has no ``"observation"``.

    Examples:
        >>> from torchrl_mbrl.envs import get_task
        >>> from torchrl_mbrl.models import DynamicsModel
        >>> task = get_task("Pendulum-v1")  # doctest: +SKIP
        >>> model = DynamicsModel(3, 1, task=task, hidden_sizes=(32,))  # doctest: +SKIP
        >>> env = ModelEnv(model, task, action_low=-2.0, action_high=2.0)  # doctest: +SKIP
        >>> td = env.reset(TensorDict({"observation": torch.zeros(10, 20, 3)}, [10, 20]))
        ... # doctest: +SKIP
        >>> env.rollout(15, auto_reset=False, tensordict=td, break_when_any_done=False)["next",
        ...     "reward"].shape  # doctest: +SKIP
        torch.Size([10, 20, 15, 1])
    """

    def __init__(
        self,
        dynamics_model: DynamicsModel,
        task: Task,
        *,
        action_low: float | Sequence[float] | Tensor,
        action_high: float | Sequence[float] | Tensor,
        propagation: str = "tsinf",
        batch_size: Sequence[int] = (),
        device: torch.device | str | None = None,
        seed: int | None = None,
        initial_obs_fn: Callable[[torch.Size], Tensor] | None = None,
    ) -> None:
        if propagation not in _PROPAGATIONS:
            raise ValueError(f"propagation must be one of {_PROPAGATIONS}, got {propagation!r}.")
        if task.obs_dim != dynamics_model.obs_dim or task.action_dim != dynamics_model.action_dim:
            raise ValueError(
                f"task {task.env_id} (obs {task.obs_dim}, action {task.action_dim}) does not match "
                f"the dynamics model (obs {dynamics_model.obs_dim}, action "
                f"{dynamics_model.action_dim})."
            )
        if device is None:
            device = dynamics_model.input_mean.device
        device = torch.device(device)
        self._gen = torch.Generator(device=device)
        self._gen.manual_seed(
            int(seed) if seed is not None else int(torch.randint(2**62, ()).item())
        )
        world_model = dynamics_model.as_tensordict_module(propagation, generator=self._gen)
        super().__init__(world_model, device=device, batch_size=torch.Size(batch_size))
        self.dynamics_model = dynamics_model
        self.task = task
        self.propagation = propagation
        self.initial_obs_fn = initial_obs_fn
        o, a = task.obs_dim, task.action_dim
        bs = tuple(self.batch_size)
        low = torch.as_tensor(action_low, dtype=torch.float32, device=device).expand(a).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32, device=device).expand(a).clone()
        if not bool((low < high).all()):
            raise ValueError(f"action_low must be < action_high, got {low} and {high}.")
        self.action_low, self.action_high = low, high
        self.observation_spec = Composite(
            observation=Unbounded(shape=(*bs, o), dtype=torch.float32, device=device),
            member=Unbounded(shape=bs, dtype=torch.long, device=device),
            shape=bs,
            device=device,
        )
        self.action_spec = Bounded(
            low=low.expand(*bs, a), high=high.expand(*bs, a), shape=(*bs, a), device=device
        )
        self.reward_spec = Unbounded(shape=(*bs, 1), dtype=torch.float32, device=device)
        self.done_spec = Composite(
            done=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=device),
            terminated=Categorical(2, shape=(*bs, 1), dtype=torch.bool, device=device),
            shape=bs,
            device=device,
        )

    # ------------------------------------------------------------------------------------
    def step_tensors(
        self,
        obs: Tensor,
        action: Tensor,
        member: Tensor,
        done: Tensor | None = None,
        *,
        propagation: str | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One imagined step without tensordicts (the planner's hot loop).

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]` (clamped to the action bounds).
            member (Tensor): long `[...]`.
            done (Tensor, optional): bool `[...]`, rows already terminated.
            propagation (str, optional): overrides the env's ``propagation`` for this call.

        Returns:
            ``(next_obs [..., o], reward [...], terminated bool [...], member [...])``; the
            reward comes from ``task.reward``, terminated rows keep ``obs`` and get reward 0.
        """
        action = torch.maximum(torch.minimum(action, self.action_high), self.action_low)
        propagation = self.propagation if propagation is None else propagation
        if propagation not in _PROPAGATIONS:
            raise ValueError(f"propagation must be one of {_PROPAGATIONS}, got {propagation!r}.")
        next_obs, _, member = self.dynamics_model.sample(
            obs, action, member, propagation=propagation, generator=self._gen
        )
        next_obs, reward, terminated = self._task_step(obs, action, next_obs, done)
        return next_obs, reward, terminated, member

    def nominal_step(
        self, obs: Tensor, action: Tensor, done: Tensor | None = None
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One step of the elites' mean prediction with its ensemble disagreement.

        The deterministic counterpart of :meth:`step_tensors` used by the planner's
        disagreement penalty (see :meth:`DynamicsModel.elite_mean_step`).

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]` (clamped to the action bounds).
            done (Tensor, optional): bool `[...]`, rows already terminated.

        Returns:
            ``(next_obs [..., o], reward [...], terminated bool [...], disagreement [...])``;
            terminated rows keep ``obs`` and get reward 0 and disagreement 0.
        """
        action = torch.maximum(torch.minimum(action, self.action_high), self.action_low)
        next_obs, _, disagreement = self.dynamics_model.elite_mean_step(obs, action)
        next_obs, reward, terminated = self._task_step(obs, action, next_obs, done)
        if done is not None:
            disagreement = torch.where(done.to(torch.bool), 0.0, disagreement)
        return next_obs, reward, terminated, disagreement

    def _task_step(
        self, obs: Tensor, action: Tensor, next_obs: Tensor, done: Tensor | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        # The task's reward/termination; rows already done are absorbing (obs kept, reward 0).
        reward = self.task.reward(obs, action, next_obs)
        terminated = self.task.termination(obs, action, next_obs)
        if done is not None:
            done = done.to(torch.bool)
            next_obs = torch.where(done.unsqueeze(-1), obs, next_obs)
            reward = torch.where(done, torch.zeros_like(reward), reward)
            terminated = terminated | done
        return next_obs, reward, terminated

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = tensordict.get("observation")
        action = tensordict.get("action")
        member = tensordict.get("member", None)
        if member is None:
            member = self.dynamics_model.sample_members(obs.shape[:-1], self._gen)
        done = tensordict.get("terminated", None)
        if done is not None:
            done = done.squeeze(-1)
        next_obs, reward, terminated, member = self.step_tensors(obs, action, member, done)
        terminated = terminated.unsqueeze(-1)
        return TensorDict(
            {
                "observation": next_obs.to(torch.float32),
                "member": member,
                "reward": reward.unsqueeze(-1).to(torch.float32),
                "terminated": terminated,
                "done": terminated.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        if tensordict is not None and "observation" in tensordict.keys():
            obs = tensordict.get("observation").to(self.device, torch.float32)
            batch = tensordict.batch_size
        elif self.initial_obs_fn is not None:
            batch = tensordict.batch_size if tensordict is not None else self.batch_size
            obs = self.initial_obs_fn(batch).to(self.device, torch.float32)
        else:
            raise ValueError(
                "ModelEnv.reset needs a tensordict with an 'observation' entry (the start "
                "states), or pass initial_obs_fn=... when building the env."
            )
        if obs.shape[-1] != self.task.obs_dim:
            raise ValueError(
                f"observation must be [..., {self.task.obs_dim}], got {tuple(obs.shape)}."
            )
        batch = obs.shape[:-1] if len(batch) == 0 else batch
        member = self.dynamics_model.sample_members(batch, self._gen)
        false = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {"observation": obs, "member": member, "terminated": false, "done": false.clone()},
            batch_size=batch,
            device=self.device,
        )

    def maybe_reset(self, tensordict: TensorDictBase) -> TensorDictBase:
        """No automatic resets: a terminated imagined particle is absorbing.

        ``EnvBase.rollout(..., break_when_any_done=False)`` would otherwise restart done rows
        from :meth:`reset`; for planning, their return must stop accruing instead (which
        :meth:`_step` does for rows whose ``"terminated"`` is set).
        """
        return tensordict

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self._gen.manual_seed(int(seed))
