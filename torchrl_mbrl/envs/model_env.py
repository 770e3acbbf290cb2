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

from torchrl_mbrl._common.nonfinite import NonFiniteError

if TYPE_CHECKING:
    from torchrl_mbrl.envs.tasks import Task
    from torchrl_mbrl.models.dynamics import DynamicsModel

__all__ = ["ModelEnv"]


def _available_device(device: torch.device | str) -> torch.device:
    # Allocating is the one check that covers every backend (cuda, mps, xpu, ...).
    try:
        return torch.empty(0, device=device).device
    except (RuntimeError, AssertionError) as err:
        raise ValueError(
            f"device {str(device)!r} is not available in this torch build ({err}); build the "
            "ModelEnv (and its DynamicsModel) with device='cpu' or on an available device."
        ) from err


class ModelEnv(ModelBasedEnvBase):
    """Imagined environment over a learned dynamics model and a task's known reward.

    Keys: ``"observation"`` `[*bs, o]` (float32), ``"member"`` long `[*bs]` (the ensemble
    member of each particle), ``"action"`` `[*bs, a]`, ``("next", "reward")`` `[*bs, 1]`,
    ``("next", "terminated")`` and ``("next", "done")`` bool `[*bs, 1]`. ``"observation"`` and
    ``"member"`` are the env's state: both are in ``state_spec`` (and ``observation_spec``),
    so TorchRL transforms (``StepCounter``, ``InitTracker``, ...) carry them into
    :meth:`reset` and :meth:`step`. The env is not batch-locked: a tensordict whose leading
    dims are ``batch_size`` followed by any others (e.g. candidates x particles) works.

    :meth:`reset` keeps a given ``td["observation"]`` (and ``td["member"]``) and otherwise
    draws start states: rows of ``initial_obs`` (e.g. the model's training observations)
    sampled uniformly, or ``initial_obs_fn(batch_shape)``. Members not given are drawn from
    the elites. With ``initial_obs``, ``env.rollout(n)`` and ``check_env_specs(env)`` work
    out of the box. A terminated row stays terminated: its observation is frozen and its
    reward is 0 from then on; the env never auto-resets (:meth:`maybe_reset` is a no-op).
    Under a ``TransformedEnv``, ``rollout`` uses TorchRL's own ``maybe_reset``, which restarts
    done rows from fresh start states (``initial_obs``), as for any TorchRL env;
    :class:`~torchrl_mbrl.planners.PETSPlanner` steps such envs without auto-resets.
    :meth:`step` casts the observation and action to float32 and raises
    :class:`~torchrl_mbrl._common.nonfinite.NonFiniteError` when the model produces a non-finite
    next
    observation or reward (a diverged or NaN model must not look like a plausible one).

    Observation transforms that rewrite ``"observation"`` (e.g. ``ObservationNorm``) also
    rewrite the state the next step reads: declare their inverse (``in_keys_inv=
    ["observation"]``), as for any TorchRL env whose observation is its state.

    Args:
        dynamics_model (DynamicsModel): the learned model (already fitted for useful rollouts).
            It is also the ``world_model`` that ``ModelBasedEnvBase`` requires (the base class
            only stores it and moves it to ``device``); :meth:`step` calls it through
            :meth:`step_tensors`, which adds the task's reward and termination.
        task (Task): reward and termination functions; dims must match the model.

    Keyword Args:
        action_low, action_high (float or Tensor): action bounds `[a]` (actions are clamped).
        propagation (str): ``"tsinf"`` (default), ``"ts1"`` or ``"expectation"``
            (``DynamicsModel.propagations``).
        batch_size (Sequence[int]): batch size of the specs (default ``()``).
        device: defaults to the model's device; must be available and match the model's.
        seed (int, optional): seeds this env's generator (start states, member draws and
            transition noise).
        initial_obs (Tensor, optional): `[N, o]` start states that :meth:`reset` samples from
            when the tensordict has no ``"observation"``.
        initial_obs_fn (Callable, optional): ``batch_shape -> obs [*batch_shape, o]``, used
            instead when no ``initial_obs`` is given.

    Examples:
        >>> from tensordict import TensorDict
        >>> from torchrl.envs.utils import check_env_specs
        >>> from torchrl_mbrl.envs import get_task
        >>> from torchrl_mbrl.models import DynamicsModel
        >>> task = get_task("Pendulum-v1")
        >>> model = DynamicsModel(3, 1, task=task, num_members=3, num_elites=2,
        ...                       hidden_sizes=(16,), seed=0)
        >>> env = ModelEnv(model, task, action_low=-2.0, action_high=2.0, seed=0,
        ...                initial_obs=torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]]))
        >>> check_env_specs(env)
        >>> env.rollout(4)["next", "observation"].shape
        torch.Size([4, 3])
        >>> td = env.reset(TensorDict({"observation": torch.zeros(10, 20, 3)}, [10, 20]))
        >>> env.rollout(15, auto_reset=False, tensordict=td, break_when_any_done=False)["next",
        ...     "reward"].shape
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
        initial_obs: Tensor | None = None,
        initial_obs_fn: Callable[[torch.Size], Tensor] | None = None,
    ) -> None:
        propagations = tuple(dynamics_model.propagations)
        if propagation not in propagations:
            raise ValueError(f"propagation must be one of {propagations}, got {propagation!r}.")
        if task.obs_dim != dynamics_model.obs_dim or task.action_dim != dynamics_model.action_dim:
            raise ValueError(
                f"task {task.env_id} (obs {task.obs_dim}, action {task.action_dim}) does not match "
                f"the dynamics model (obs {dynamics_model.obs_dim}, action "
                f"{dynamics_model.action_dim})."
            )
        model_device = dynamics_model.input_mean.device
        device = model_device if device is None else _available_device(device)
        if device != model_device:
            raise ValueError(
                f"the dynamics model is on {model_device} but the ModelEnv was asked for "
                f"{device}; move the model first (model.to({str(device)!r})) or leave "
                "device=None."
            )
        self._gen = torch.Generator(device=device)
        self._gen.manual_seed(
            int(seed) if seed is not None else int(torch.randint(2**62, ()).item())
        )
        super().__init__(dynamics_model, device=device, batch_size=torch.Size(batch_size))
        self.dynamics_model = dynamics_model
        self.task = task
        self.propagation = propagation
        o, a = task.obs_dim, task.action_dim
        if initial_obs is not None:
            initial_obs = torch.as_tensor(initial_obs).to(device, torch.float32)
            if initial_obs.dim() != 2 or initial_obs.shape[-1] != o or initial_obs.shape[0] < 1:
                raise ValueError(
                    f"initial_obs must be [N >= 1, {o}] start states, got "
                    f"{tuple(initial_obs.shape)}."
                )
            if not bool(torch.isfinite(initial_obs).all()):
                raise NonFiniteError("initial_obs contains NaN or inf rows; drop them first.")
        self.initial_obs = initial_obs
        self.initial_obs_fn = initial_obs_fn
        bs = tuple(self.batch_size)
        low = torch.as_tensor(action_low, dtype=torch.float32, device=device).expand(a).clone()
        high = torch.as_tensor(action_high, dtype=torch.float32, device=device).expand(a).clone()
        if not bool((low < high).all()):
            raise ValueError(f"action_low must be < action_high, got {low} and {high}.")
        self.action_low, self.action_high = low, high

        def state() -> Composite:
            return Composite(
                observation=Unbounded(shape=(*bs, o), dtype=torch.float32, device=device),
                member=Categorical(
                    dynamics_model.num_members, shape=bs, dtype=torch.long, device=device
                ),
                shape=bs,
                device=device,
            )

        self.observation_spec = state()
        self.state_spec = state()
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

    @property
    def generator(self) -> torch.Generator:
        """The generator of every draw this env makes (start states, members, model noise):
        its ``get_state``/``set_state`` checkpoint the env's randomness."""
        return self._gen

    @property
    def elite_ids(self) -> Tensor:
        """Long `[E_elite]`: the ensemble members that propagate particles (the model's elites)."""
        return self.dynamics_model.elite_indices.to(self.device, torch.long)

    # ------------------------------------------------------------------------------------
    def step_tensors(
        self,
        obs: Tensor,
        action: Tensor,
        member: Tensor,
        done: Tensor | None = None,
        *,
        propagation: str | None = None,
        dtype: torch.dtype | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One imagined step without tensordicts (the planner's hot loop).

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]` (clamped to the action bounds).
            member (Tensor): long `[...]`.
            done (Tensor, optional): bool `[...]`, rows already terminated.

        Keyword Args:
            propagation (str, optional): this call's propagation (default: the env's).
            dtype (torch.dtype, optional): compute dtype of the ensemble matmuls (e.g.
                ``torch.bfloat16``); the task's reward and the state update stay float32.
                Default: the model's ``sample_dtype``.
            generator (torch.Generator, optional): this call's noise and member draws
                (default: the env's own :attr:`generator`); a diagnostic that must not move
                the env's stream passes its own (on the env's device).

        Returns:
            ``(next_obs [..., o], reward [...], terminated bool [...], member [...])``; the
            reward comes from ``task.reward``, terminated rows keep ``obs`` and get reward 0.
            Non-finite model outputs are passed through (the planner ranks them last).
        """
        action = torch.maximum(torch.minimum(action, self.action_high), self.action_low)
        next_obs, _, member = self.dynamics_model.sample(
            obs,
            action,
            member,
            propagation=self.propagation if propagation is None else propagation,
            generator=self._gen if generator is None else generator,
            dtype=dtype,
            allow_nonfinite=True,  # the planner ranks such rows last; _step refuses them
        )
        next_obs, reward, terminated = self._task_step(obs, action, next_obs, done)
        return next_obs, reward, terminated, member

    def nominal_step(
        self,
        obs: Tensor,
        action: Tensor,
        done: Tensor | None = None,
        *,
        dtype: torch.dtype | None = None,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """One step of the elites' mean prediction with its ensemble disagreement.

        The deterministic counterpart of :meth:`step_tensors` used by the planner's
        disagreement penalty (see :meth:`DynamicsModel.elite_mean_step`).

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]` (clamped to the action bounds).
            done (Tensor, optional): bool `[...]`, rows already terminated.

        Keyword Args:
            dtype (torch.dtype, optional): compute dtype of the ensemble call.

        Returns:
            ``(next_obs [..., o], reward [...], terminated bool [...], disagreement [...])``;
            terminated rows keep ``obs`` and get reward 0 and disagreement 0.
        """
        action = torch.maximum(torch.minimum(action, self.action_high), self.action_low)
        next_obs, _, disagreement = self.dynamics_model.elite_mean_step(obs, action, dtype=dtype)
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
        # A non-finite model output must not score as a clean termination (tasks flag such
        # states terminal, and a reward of obs/action alone would stay finite): its reward is
        # NaN, so the planner ranks the candidate last and _step refuses it.
        reward = torch.where(torch.isfinite(next_obs).all(-1), reward, float("nan"))
        if done is not None:
            done = done.to(torch.bool)
            next_obs = torch.where(done.unsqueeze(-1), obs, next_obs)
            reward = torch.where(done, torch.zeros_like(reward), reward)
            terminated = terminated | done
        return next_obs, reward, terminated

    def _observation(self, tensordict: TensorDictBase, where: str) -> Tensor:
        obs = tensordict.get("observation", None)
        if obs is None:
            raise KeyError(
                f"ModelEnv.{where} needs the current state under 'observation' [..., "
                f"{self.task.obs_dim}] in the tensordict; start from env.reset(td) or set "
                "td['observation'] (got keys "
                f"{sorted(str(k) for k in tensordict.keys(True, True))})."
            )
        if obs.shape[-1:] != (self.task.obs_dim,):
            raise ValueError(
                f"observation must be [..., {self.task.obs_dim}], got {tuple(obs.shape)}."
            )
        return obs.to(self.device, torch.float32)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs = self._observation(tensordict, "step")
        action = tensordict.get("action").to(self.device, torch.float32)
        member = tensordict.get("member", None)
        if member is None:
            # A state given without its member (e.g. a start observation not passed through
            # reset): draw one and record it with the state, as reset would have.
            member = self.dynamics_model.sample_members(obs.shape[:-1], self._gen)
            tensordict.set("member", member)
        done = tensordict.get("terminated", None)
        if done is None:
            false = torch.zeros(*obs.shape[:-1], 1, dtype=torch.bool, device=self.device)
            tensordict.set("terminated", false)
            tensordict.set("done", false.clone())
        else:
            done = done.squeeze(-1)
        next_obs, reward, terminated, member = self.step_tensors(obs, action, member, done)
        if not (bool(torch.isfinite(next_obs).all()) and bool(torch.isfinite(reward).all())):
            bad = ~(torch.isfinite(next_obs).all(-1) & torch.isfinite(reward))
            raise NonFiniteError(
                f"ModelEnv.step: the model produced a non-finite next observation or reward "
                f"on {int(bad.sum())} of {bad.numel()} rows (NaN/inf weights or inputs far "
                "outside the training data); refit the model on finite data."
            )
        terminated = terminated.unsqueeze(-1)
        return TensorDict(
            {
                "observation": next_obs,
                "member": member,
                "reward": reward.unsqueeze(-1).to(torch.float32),
                "terminated": terminated,
                "done": terminated.clone(),
            },
            batch_size=tensordict.batch_size,
            device=self.device,
        )

    def _start_obs(self, batch: torch.Size) -> Tensor:
        if self.initial_obs is not None:
            rows = torch.randint(
                self.initial_obs.shape[0], tuple(batch), generator=self._gen, device=self.device
            )
            return self.initial_obs[rows]
        if self.initial_obs_fn is not None:
            return torch.as_tensor(self.initial_obs_fn(batch)).to(self.device, torch.float32)
        raise ValueError(
            "ModelEnv.reset needs a tensordict with an 'observation' entry (the start states), "
            "or build the env with initial_obs=<[N, obs_dim] states> (e.g. the model's "
            "training observations) or initial_obs_fn=..."
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        if tensordict is not None and "observation" in tensordict.keys():
            obs = self._observation(tensordict, "reset")
            batch = tensordict.batch_size
            batch = obs.shape[:-1] if len(batch) == 0 else batch
        else:
            batch = tensordict.batch_size if tensordict is not None else self.batch_size
            obs = self._start_obs(batch)
            if obs.shape != (*batch, self.task.obs_dim):
                raise ValueError(
                    f"start states must be [*{tuple(batch)}, {self.task.obs_dim}], got "
                    f"{tuple(obs.shape)}."
                )
        member = tensordict.get("member", None) if tensordict is not None else None
        if member is None or member.shape != batch:
            member = self.dynamics_model.sample_members(batch, self._gen)
        terminated = torch.zeros(*batch, 1, dtype=torch.bool, device=self.device)
        return TensorDict(
            {
                "observation": obs,
                "member": member.to(self.device, torch.long),
                "terminated": terminated,
                "done": terminated.clone(),
            },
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
