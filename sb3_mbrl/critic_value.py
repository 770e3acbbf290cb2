"""A trained SB3 ``SAC`` / ``MBPO`` agent's critic as a state-value function on flat observations.

The bridge between the two packages: :class:`SACStateValue` turns an agent's twin Q-critic
and actor into ``V(s) = E_{a ~ pi(.|s)} [min_i Q_i(s, a)]`` on the flat observations that
``torchrl_mbrl``'s model envs carry, so ``PETSPlanner(..., terminal_value=...)`` can plan with
a policy's value at the end of its horizon (plan at test time with a critic trained by MBPO).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import torch as th
from stable_baselines3 import SAC
from torch import nn

from sb3_mbrl.mbpo.obs_layout import ObsLayout

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecNormalize

__all__ = ["SACStateValue"]


class SACStateValue(nn.Module):
    """
    The state value of a trained SB3 ``SAC`` (or ``MBPO``) agent, ``[*, o] -> [*]``.

    ``V(s) = E_{a ~ pi(.|s)} [Q(s, a)]`` with ``Q`` the minimum (``critic="min"``, what SAC's
    targets use) or the mean of the twin critics. With ``num_action_samples=0`` the action is
    the actor's deterministic (mean) action, one critic call per state; with ``n > 0`` the
    expectation is the mean over ``n`` sampled actions; ``soft=True`` adds SAC's entropy term
    ``- alpha * log pi(a|s)`` (the soft value SAC's targets bootstrap from). The values are in
    the agent's reward units and discounting (``gamma``): a planner that adds them to its
    returns must score with the same reward (for MBPO, the env's).

    Observations are the flat vectors of ``torchrl_mbrl``'s tasks and model envs; for an
    agent trained on a goal-``Dict`` env (``MultiInputPolicy``) they are split back into
    ``observation``, ``achieved_goal`` and ``desired_goal`` in :func:`torchrl_mbrl.envs.make_env`'s
    flattening order. An agent trained under ``VecNormalize`` needs ``vec_normalize=`` (its
    observation statistics are applied here, in torch). Image or discrete observations are
    refused: a flat vector cannot rebuild them.

    The module holds no parameters of its own: it reads the agent's live networks, so a value
    built before more training sees the newer critic.

    :param agent: a trained ``SAC`` or ``MBPO``.
    :param critic: ``"min"`` (default) or ``"mean"`` of the critics' outputs.
    :param num_action_samples: ``0`` (default) for the deterministic action, else the number of
        actions sampled per state for the expectation.
    :param soft: subtract ``alpha * log pi(a|s)`` (needs ``num_action_samples > 0``).
    :param vec_normalize: the ``VecNormalize`` the agent was trained under (its observation
        normalisation), if any.
    :param seed: seeds the action samples (``None``: torch's global generator).

    Examples:
        >>> from stable_baselines3 import SAC
        >>> agent = SAC("MlpPolicy", "Pendulum-v1", learning_starts=0, seed=0)
        >>> value = SACStateValue(agent)
        >>> value(th.zeros(5, 3)).shape
        torch.Size([5])
    """

    def __init__(
        self,
        agent: SAC,
        *,
        critic: Literal["min", "mean"] = "min",
        num_action_samples: int = 0,
        soft: bool = False,
        vec_normalize: VecNormalize | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(agent, SAC):
            raise TypeError(f"SACStateValue needs an SB3 SAC or MBPO agent, got {type(agent)}.")
        if critic not in ("min", "mean"):
            raise ValueError(f"critic must be 'min' or 'mean', got {critic!r}.")
        if num_action_samples < 0:
            raise ValueError(f"num_action_samples must be >= 0, got {num_action_samples}.")
        if soft and num_action_samples == 0:
            raise ValueError(
                "soft=True needs sampled actions (the entropy term is E[-log pi(a|s)]): pass "
                "num_action_samples >= 1."
            )
        space = agent.observation_space
        self._layout = ObsLayout(space)  # refuses images / discrete entries with SB3's message
        if self._layout.is_dict and any(
            k not in self._layout.vector_keys for k in self._layout.carried_keys
        ):
            raise ValueError(
                "SACStateValue rebuilds the agent's observation from a flat vector; the Dict "
                f"{space} has entries a flat vector does not hold ({self._layout.carried_keys})."
            )
        self.agent = agent
        self.critic_reduce = critic
        self.num_action_samples = int(num_action_samples)
        self.soft = bool(soft)
        self.obs_dim = self._layout.dim(self._layout.vector_keys)
        self._generator = None if seed is None else th.Generator(agent.device).manual_seed(seed)
        self._norm: tuple[th.Tensor, th.Tensor, float, float] | None = None
        if vec_normalize is not None:
            if not getattr(vec_normalize, "norm_obs", False):
                self._norm = None
            elif isinstance(vec_normalize.obs_rms, dict):
                raise ValueError(
                    "SACStateValue applies VecNormalize's statistics to flat observations; "
                    "per-key Dict statistics are not supported."
                )
            else:
                rms = vec_normalize.obs_rms
                to = dict(device=agent.device, dtype=th.float32)
                self._norm = (
                    th.as_tensor(rms.mean, **to), th.as_tensor(rms.var, **to),
                    float(vec_normalize.epsilon), float(vec_normalize.clip_obs),
                )

    def _observation(self, flat: th.Tensor) -> th.Tensor | dict[str, th.Tensor]:
        if self._norm is not None:
            mean, var, eps, clip = self._norm
            flat = ((flat - mean) / th.sqrt(var + eps)).clamp(-clip, clip)
        if not self._layout.is_dict:
            return flat.reshape(flat.shape[0], *self._layout.shapes[None])
        out, start = {}, 0
        for key in self._layout.vector_keys:
            size = int(np.prod(self._layout.shapes[key]))
            out[key] = flat[:, start : start + size].reshape(-1, *self._layout.shapes[key])
            start += size
        return out

    def _q(self, obs: Any, action: th.Tensor) -> th.Tensor:
        q = th.cat(self.agent.critic(obs, action), dim=-1)  # [N, n_critics]
        return q.min(-1).values if self.critic_reduce == "min" else q.mean(-1)

    @th.no_grad()
    def forward(self, observation: th.Tensor) -> th.Tensor:
        """``V(s)`` `[*]` of flat observations `[*, o]` (returned on their device)."""
        if observation.shape[-1] != self.obs_dim:
            raise ValueError(
                f"SACStateValue expects observations [*, {self.obs_dim}] (the agent's flat "
                f"observation), got {tuple(observation.shape)}."
            )
        batch = observation.shape[:-1]
        flat = observation.reshape(-1, self.obs_dim).to(self.agent.device, th.float32)
        obs = self._observation(flat)
        actor = self.agent.actor
        was_training = actor.training
        self.agent.policy.set_training_mode(False)
        try:
            if self.num_action_samples == 0:
                value = self._q(obs, actor(obs, deterministic=True))
            else:
                mean_actions, log_std, kwargs = actor.get_action_dist_params(obs)
                dist = actor.action_dist.proba_distribution(mean_actions, log_std, **kwargs)
                values = []
                for _ in range(self.num_action_samples):
                    gaussian = dist.distribution.mean + dist.distribution.stddev * th.randn(
                        mean_actions.shape, generator=self._generator, device=flat.device
                    )
                    action = th.tanh(gaussian)
                    v = self._q(obs, action)
                    if self.soft:
                        log_prob = dist.log_prob(action, gaussian)
                        v = v - self._alpha() * log_prob
                    values.append(v)
                value = th.stack(values).mean(0)
        finally:
            self.agent.policy.set_training_mode(was_training)
        return value.reshape(batch).to(observation.device)

    def _alpha(self) -> th.Tensor:
        fixed = getattr(self.agent, "ent_coef_tensor", None)
        if fixed is not None:
            return fixed
        return th.exp(self.agent.log_ent_coef.detach())

    def as_tensordict_module(
        self, in_key: Any = "observation", out_key: Any = "state_value"
    ) -> Any:
        """A ``tensordict.nn.TensorDictModule`` reading ``in_key`` `[*, o]`, writing
        ``out_key`` `[*, 1]` (TorchRL's value-module convention).

        :param in_key: the observation key.
        :param out_key: the value key.
        :return: the module.
        """
        from tensordict.nn import TensorDictModule

        return TensorDictModule(_Unsqueezed(self), in_keys=[in_key], out_keys=[out_key])


class _Unsqueezed(nn.Module):
    def __init__(self, value: SACStateValue) -> None:
        super().__init__()
        self.value = value

    def forward(self, observation: th.Tensor) -> th.Tensor:
        return self.value(observation).unsqueeze(-1)
