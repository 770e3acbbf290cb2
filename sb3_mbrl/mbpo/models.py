"""MBPO's models: the dynamics model, the termination function and the branches' policy."""

from __future__ import annotations

import logging
from collections.abc import Iterator
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecNormalize

from torchrl_mbrl.envs.tasks import Task, task_for_observation
from torchrl_mbrl.models.branches import (
    BranchRows,
    Obs,
    Termination,
    obs_map,
    rollout_branches,
    take_rows,
)

__all__ = ["ModelMixin"]

_LOG = logging.getLogger(__name__)



class ModelMixin:
    """
    What :class:`~sb3_mbrl.MBPO` builds around SAC: its dynamics model, its termination
    function (given, the registered task's, or learned) and the model branches of its policy
    (:func:`torchrl_mbrl.models.branches.rollout_branches`) that fill its model pool
    (:meth:`generate_branches`).
    """

    def _resolve_termination(self) -> tuple[Any, Termination, th.nn.Module | None]:
        fn = self.termination_fn
        full_dim = self._layout.dim(self._layout.vector_keys)
        task = None
        if self._env_id is not None:
            try:
                # the registered task, or its view over gymnasium's standard observation
                task = task_for_observation(self._env_id, full_dim)
            except ValueError as err:
                if not self._layout.is_dict:
                    raise ValueError(
                        f"{err} Or pass termination_fn=... for this observation."
                    ) from None
                task = None
        if fn is not None:
            if isinstance(fn, Task):
                return fn, fn.termination, None
            if not callable(fn):
                raise TypeError(f"termination_fn must be callable or a Task, got {type(fn)}.")
            return task, fn, None
        if task is not None:
            return task, task.termination, None
        from torchrl_mbrl.models.termination import TerminationModel

        # logged, not warnings.warn: SB3's own tests assert that SAC's code paths stay silent
        _LOG.warning(
            "MBPO found no termination function for env id %r: it learns one from the real "
            "terminations (an extension, not original MBPO). Pass termination_fn=(obs, action, "
            "next_obs) -> bool tensor to use the exact one.",
            self._env_id,
        )
        kwargs = dict(self.config.termination_kwargs)
        kwargs.setdefault("seed", self._stream_seeds["termination"])
        model = TerminationModel(full_dim, device=self.device, **kwargs)
        return None, model, model

    def _make_dynamics_model(self) -> th.nn.Module:
        cls = self.dynamics_model_class
        if cls is None:
            from torchrl_mbrl.models.dynamics import DynamicsModel

            cls = DynamicsModel
        kwargs = self.config.dynamics_model_kwargs()
        sizes = self.config.model.model_kwargs()
        task = self._task
        if task is not None and (self._layout.is_dict or task.action_dim != self.action_dim):
            task = None  # the model's state is not the task's observation
        kwargs.setdefault("task", task)
        return cls(
            self.obs_dim,
            self.action_dim,
            num_members=int(sizes["num_members"]),
            num_elites=int(sizes["num_elites"]),
            learn_reward=not self._goal_reward,
            device=self.device,
            seed=self._stream_seeds["dynamics"],
            **kwargs,
        )

    def _unscale_action(self, scaled: th.Tensor) -> th.Tensor:
        return self._action_low + 0.5 * (scaled + 1.0) * (self._action_high - self._action_low)

    def _to_torch(self, obs: Any) -> Any:
        return obs_map(lambda a: th.as_tensor(a, device=self.device), obs)

    def _branches(
        self, start: Obs, length: int, gen: th.Generator, **kwargs: Any
    ) -> Iterator[BranchRows]:
        """The model branches of the current stochastic policy from ``start`` (`[n, ...]`)
        (:func:`torchrl_mbrl.models.branches.rollout_branches`): the policy samples from the
        global torch generator (as SB3's), the model (TS1: a fresh elite per row) from ``gen``;
        rewards are the model's, or a goal env's ``compute_reward``."""
        return rollout_branches(
            start,
            length,
            policy=self._branch_policy,
            model=self.dynamics_model,
            termination=self._termination,
            generator=gen,
            to_env_action=self._unscale_action,
            observation=self._layout,
            reward_fn=self._goal_rewards if self._goal_reward else None,
            **kwargs,
        )

    def _branch_policy(self, obs: Obs) -> th.Tensor:
        n = int(self._layout.state(obs).shape[0])
        return self.actor(self._policy_obs(obs), deterministic=False).reshape(n, self.action_dim)

    def _policy_obs(self, obs: Obs) -> Obs:
        # SAC learns on VecNormalize-normalised observations; the model pool keeps raw ones
        # (like SB3's buffers), so normalise here for the branch policy.
        env = self._vec_normalize_env
        if env is None or not isinstance(env, VecNormalize) or not env.norm_obs:
            return obs
        if isinstance(obs, dict):
            normed = env.normalize_obs({k: v.cpu().numpy() for k, v in obs.items()})
            return {k: th.as_tensor(v, device=self.device) for k, v in normed.items()}  # type: ignore[union-attr]
        mean = th.as_tensor(env.obs_rms.mean, dtype=obs.dtype, device=obs.device)
        var = th.as_tensor(env.obs_rms.var, dtype=obs.dtype, device=obs.device)
        return th.clamp((obs - mean) / th.sqrt(var + env.epsilon), -env.clip_obs, env.clip_obs)

    def _goal_rewards(self, obs: Obs, action: th.Tensor, next_obs: Obs) -> th.Tensor:
        assert isinstance(next_obs, dict) and self.env is not None
        achieved = next_obs["achieved_goal"].cpu().numpy()
        desired = next_obs["desired_goal"].cpu().numpy()
        infos = [{} for _ in range(achieved.shape[0])]
        reward = self.env.env_method("compute_reward", achieved, desired, infos, indices=[0])[0]
        return th.as_tensor(np.asarray(reward, dtype=np.float32), device=self.device).reshape(-1)

    def _certain(self, state: th.Tensor, action: th.Tensor) -> th.Tensor:
        # Extension (not original MBPO): a branch stops where the ensemble disagrees.
        threshold = self.config.rollout_disagreement_threshold
        assert threshold is not None
        pred = self.dynamics_model.predict(state, action)
        disagreement = (pred.epistemic_var / pred.aleatoric_var.clamp_min(1e-12)).mean(dim=-1)
        return disagreement <= threshold

    # --- model branches --------------------------------------------------------------------
    @th.no_grad()
    def generate_branches(self) -> dict[str, float]:
        """
        Roll the current policy through the model from real start states; fill the model pool.

        All branches advance together, one batched policy call and one batched model call per
        step, on torch tensors on ``device``. Terminated branches, and rows with a non-finite
        prediction, are dropped from the following steps; non-finite rows are never stored.

        :return: Rollout statistics (also logged under ``model/``)
        """
        pool = self.model_pool
        length = self.rollout_length
        n_real = self._num_real()
        pool.resize(self._model_pool_capacity(length, n_real))
        batch = self.effective_rollout_batch_size(n_real)
        gen = self._rollout_generator
        obs_all, *_ = self.real_transitions()
        num_start = len(next(iter(obs_all.values()))) if isinstance(obs_all, dict) else len(obs_all)
        start = th.randint(num_start, (batch,), generator=gen, device=self.device).cpu().numpy()
        obs = self._to_torch(take_rows(obs_all, start))

        self.policy.set_training_mode(False)
        num_rows, reward_sum, num_done, num_uncertain, num_cut = 0, 0.0, 0, 0, 0
        threshold = self.config.rollout_disagreement_threshold
        accept = None if threshold is None else self._certain
        for rows in self._branches(obs, length, gen, accept=accept):
            step = rows.step
            num_cut += rows.num_nonfinite + pool.add(
                step.obs, step.action, step.next_obs, step.reward, step.done
            )
            num_uncertain += rows.num_rejected
            num_rows += int(step.action.shape[0])
            reward_sum += float(step.reward.sum())
            num_done += int(step.done.sum())
        stats = {
            "rollout_length": float(length),
            "rollout_batch_size": float(batch),
            "branch_transitions": float(num_rows),
            "mean_branch_reward": reward_sum / max(num_rows, 1),
            "branch_termination_rate": num_done / max(num_rows, 1),
            "model_pool_size": float(pool.size()),
            "nonfinite_rows_cut": float(num_cut),
            "epoch": float(self.epoch),
        }
        if self.config.rollout_disagreement_threshold is not None:
            stats["disagreement_stops"] = float(num_uncertain)
        for key, value in stats.items():
            self._record(key, value)
        return stats
