"""MBPO's non-finite guard: a real transition with NaN/inf is stopped where it enters the buffer."""

from __future__ import annotations

import warnings
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.buffers import ReplayBuffer

from torchrl_mbrl._common.nonfinite import check_transition, is_finite
from torchrl_mbrl.models.branches import take_rows

__all__ = ["NonFiniteGuardMixin"]


class NonFiniteGuardMixin:
    """
    SB3 hooks of :class:`~sb3_mbrl.MBPO` that check every real transition before it is stored
    (``config.on_nonfinite``: ``"raise"`` or ``"drop"``), replace a non-finite exploration
    action under ``"drop"`` and log the counts. Mixed into the SAC subclass before ``SAC``.
    """

    nonfinite_dropped: int  # real transitions dropped (on_nonfinite="drop")
    nonfinite_actions_replaced: int

    def _store_transition(
        self,
        replay_buffer: ReplayBuffer,
        buffer_action: np.ndarray,
        new_obs: np.ndarray | dict[str, np.ndarray],
        reward: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
    ) -> None:
        """
        Check every real transition before SB3 stores it (see ``on_nonfinite``).

        Checked per env: ``obs`` (what the policy acted on), ``action`` (buffer scale),
        ``reward`` and ``next_obs`` (``infos[i]["terminal_observation"]`` at an episode end),
        all unnormalised, as stored. The step named in errors is :attr:`num_timesteps` after
        this step (for one env: the 1-based count of env steps).
        """
        vec_norm = self._vec_normalize_env
        if vec_norm is not None:
            obs, next_obs = self._last_original_obs, vec_norm.get_original_obs()
            reward_ = vec_norm.get_original_reward()
        else:
            obs, next_obs, reward_ = self._last_obs, new_obs, reward
        terminal: dict[int, Any] = {}
        for i, done in enumerate(dones):
            if done and infos[i].get("terminal_observation") is not None:
                term = infos[i]["terminal_observation"]
                terminal[i] = term if vec_norm is None else vec_norm.unnormalize_obs(term)
        # next_obs rows of ended episodes hold the reset obs: checked as `obs` next step
        live = (
            next_obs
            if not terminal
            else take_rows(next_obs, [i for i in range(len(dones)) if i not in terminal])
        )
        if (  # one vectorised check; the per-env loop below only runs to name the culprit
            is_finite(obs)
            and is_finite(buffer_action)
            and is_finite(reward_)
            and is_finite(live)
            and all(is_finite(t) for t in terminal.values())
        ):
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
            return
        name = self._env_id or "env"
        for i in range(len(dones)):
            fields: dict[str, Any] = {
                "obs": take_rows(obs, i),
                "action": buffer_action[i],
                "reward": reward_[i],
            }
            if i in terminal:
                fields["next_obs (infos['terminal_observation'])"] = terminal[i]
            else:
                fields["next_obs"] = take_rows(next_obs, i)
            if not check_transition(
                env_id=name if len(dones) == 1 else f"{name} (env {i} of {len(dones)})",
                step=self.num_timesteps,
                on_nonfinite=self.config.on_nonfinite,  # type: ignore[arg-type]
                **fields,
            ):
                break
        else:  # every row passes on its own (the batched check saw only reset observations)
            super()._store_transition(replay_buffer, buffer_action, new_obs, reward, dones, infos)
            return
        # on_nonfinite="drop": store nothing from this VecEnv step, move on as SB3 would
        if self.nonfinite_dropped == 0:
            warnings.warn(
                f"{name}: dropped a non-finite real transition at env step {self.num_timesteps} "
                "(on_nonfinite='drop'); drops are counted under rollout/nonfinite_dropped.",
                stacklevel=2,
            )
        self.nonfinite_dropped += len(dones)
        self.logger.record("rollout/nonfinite_dropped", self.nonfinite_dropped)
        self._last_obs = new_obs  # type: ignore[assignment]
        if vec_norm is not None:
            self._last_original_obs = next_obs

    def _sample_action(
        self,
        learning_starts: int,
        action_noise: Any = None,
        n_envs: int = 1,
    ) -> tuple[np.ndarray, np.ndarray]:
        """SB3's exploration action; under ``on_nonfinite="drop"`` a non-finite one is replaced."""
        if self.config.on_nonfinite != "drop" or is_finite(self._last_obs):
            action, buffer_action = super()._sample_action(learning_starts, action_noise, n_envs)
        else:
            # The policy acts from a dropped non-finite observation (its draws stay in the
            # stream); torch's argument validation, on by default, would raise on the NaN
            # Normal before the action could be replaced below.
            validate = th.distributions.Distribution._validate_args
            th.distributions.Distribution.set_default_validate_args(False)
            try:
                action, buffer_action = super()._sample_action(
                    learning_starts, action_noise, n_envs
                )
            finally:
                th.distributions.Distribution.set_default_validate_args(validate)
        if self.config.on_nonfinite == "drop":
            # After a dropped non-finite observation the policy's action is NaN too; the env
            # gets a uniform random action instead (as before learning_starts), counted.
            bad = ~np.isfinite(buffer_action.reshape(n_envs, -1)).all(axis=1)
            if bool(bad.any()):
                random = np.stack([self.action_space.sample() for _ in range(int(bad.sum()))])
                action, buffer_action = action.copy(), buffer_action.copy()
                action[bad] = random
                buffer_action[bad] = self.policy.scale_action(random)
                self.nonfinite_actions_replaced += int(bad.sum())
                self.logger.record(
                    "rollout/nonfinite_actions_replaced", self.nonfinite_actions_replaced
                )
        return action, buffer_action

    def dump_logs(self) -> None:
        """Write SB3's rollout/time logs, plus the non-finite drop counts under ``drop``."""
        if self.config.on_nonfinite == "drop":
            self.logger.record("rollout/nonfinite_dropped", self.nonfinite_dropped)
            self.logger.record(
                "rollout/nonfinite_actions_replaced", self.nonfinite_actions_replaced
            )
        super().dump_logs()
