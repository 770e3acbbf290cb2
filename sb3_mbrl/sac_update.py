"""SAC's gradient step, fused: stable-baselines3's ``SAC.train`` math in fewer, larger passes.

:class:`FusedSACUpdate` runs the update of SB3 2.9's ``SAC.train`` (the entropy-coefficient
step, the soft TD target from the target critics, the critics' regression, the actor's step,
the Polyak update) on the same modules, optimisers and random draws, with:

- the critics evaluated as one batched ensemble (their weights stacked, ``baddbmm`` per
  layer: one call for all ``n_critics`` members), biases fused into the matrix multiplies and
  in-place activations;
- the target and next-action computation without autograd; the actor's loss through the
  critics at detached weights (SB3 also computes the critics' weight gradients there, and
  throws them away at the next ``zero_grad``);
- the closed-form gradient of the entropy-coefficient loss (no autograd graph for a scalar);
- the optimisers' fused kernels (``fused=True`` on torch's Adam, AdamW, SGD where the device
  has them; the optimiser objects and their state are SB3's);
- one multi-tensor Polyak update (``torch._foreach_lerp_``);
- no host synchronisation inside the loop: the losses stay on the device and are averaged
  once per call.

The math is SB3's: from the same state and the same minibatches it gives the same parameters
up to float rounding (``tests/mbpo/test_sac_update.py``). Where SB3's update does something the
fused step does not model (gSDE, feature extractors with parameters, batch normalisation), it
is not used: :meth:`FusedSACUpdate.unsupported` says why, and :class:`EagerSACUpdate` (SB3's
step as SB3 writes it, behind the same ``run``) does the update.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import torch as th
from stable_baselines3.common.type_aliases import ReplayBufferSamples
from stable_baselines3.common.utils import polyak_update
from torch import nn
from torch.nn import functional as F

__all__ = ["EagerSACUpdate", "FusedSACUpdate"]

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_IN_PLACE = {nn.ReLU: th.relu_, nn.Tanh: th.tanh_, nn.Sigmoid: th.sigmoid_}


def _layers(seq: nn.Module) -> tuple[list[nn.Linear], list[type]] | str:
    """The Linear layers of an SB3 ``create_mlp`` stack and its activation types, or why not."""
    modules = list(seq) if isinstance(seq, nn.Sequential) else [seq]
    linears, acts = [], []
    for m in modules:
        if isinstance(m, nn.Linear):
            linears.append(m)
        elif len(m.state_dict()) == 0 and not isinstance(m, (nn.Dropout, nn.Sequential)):
            acts.append(type(m))
        else:
            return f"the network holds a {type(m).__name__}"
    return linears, acts


def _activation(kind: type) -> Callable[[th.Tensor], th.Tensor]:
    if kind in _IN_PLACE:
        return _IN_PLACE[kind]
    module = kind()
    return module


def _use_fused_kernels(optimizer: th.optim.Optimizer, device: th.device) -> None:
    # torch's Adam/AdamW/SGD read `fused` from the param group at every step: the same
    # optimiser and state, its one-kernel implementation (CPU and CUDA float32)
    if not isinstance(optimizer, (th.optim.Adam, th.optim.AdamW, th.optim.SGD)):
        return
    if device.type not in ("cpu", "cuda"):
        return
    for group in optimizer.param_groups:
        if all(p.dtype in (th.float32, th.float64) for p in group["params"]):
            group["fused"], group["foreach"] = True, False


class _MLP:
    """An SB3 MLP (Linear, activation, ..., Linear) read as weights for a functional pass."""

    def __init__(self, linears: list[nn.Linear], acts: list[type]) -> None:
        self.linears = linears
        self.acts = [_activation(a) for a in acts]

    def __call__(self, x: th.Tensor) -> th.Tensor:
        for i, lin in enumerate(self.linears):
            w = lin.weight.t()
            x = x @ w if lin.bias is None else th.addmm(lin.bias, x, w)
            if i < len(self.acts):
                x = self.acts[i](x)
        return x


class _Ensemble:
    """``n`` MLPs of one shape (SB3's twin critics) evaluated as one batched ensemble:
    weights stacked ``[n, out, in]`` per layer, one ``baddbmm`` per layer."""

    def __init__(self, nets: list[tuple[list[nn.Linear], list[type]]]) -> None:
        self.layers = [list(layer) for layer in zip(*(linears for linears, _ in nets))]
        self.acts = [_activation(a) for a in nets[0][1]]
        self.n = len(nets)

    def stacked(self, grad: bool) -> list[tuple[th.Tensor, th.Tensor]]:
        """Per layer: weights transposed ``[n, in, out]`` and biases ``[n, 1, out]``."""
        with th.set_grad_enabled(grad):
            return [
                (
                    th.stack([lin.weight for lin in layer]).transpose(1, 2),
                    th.stack([lin.bias for lin in layer]).unsqueeze(1),
                )
                for layer in self.layers
            ]

    def __call__(self, x: th.Tensor, weights: list[tuple[th.Tensor, th.Tensor]]) -> th.Tensor:
        """``x`` ``[B, d]`` -> ``[n, B, out]``."""
        h = x.unsqueeze(0).expand(self.n, *x.shape)
        for i, (w, b) in enumerate(weights):
            h = th.baddbmm(b, h, w)
            if i < len(self.acts):
                h = self.acts[i](h)
        return h


class FusedSACUpdate:
    """
    SAC's gradient step of stable-baselines3 2.9 (``SAC.train``), fused.

    Built on a SAC (or MBPO) model: it reads the model's actor, critics, target critics,
    optimisers and entropy coefficient each call, so it follows ``load``/``set_parameters``.
    Use :meth:`unsupported` first; where it returns a reason, run SB3's ``train``.

    :param model: The SAC model whose update this runs

    Examples:
        >>> from stable_baselines3 import SAC
        >>> model = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[8, 8]))
        >>> FusedSACUpdate.unsupported(model) is None
        True
    """

    def __init__(self, model: Any) -> None:
        reason = self.unsupported(model)
        if reason is not None:
            raise ValueError(f"the fused SAC update does not apply: {reason}.")
        self.model = model
        self._built_for: tuple[int, ...] | None = None

    @staticmethod
    def unsupported(model: Any) -> str | None:
        """Why the fused step cannot run ``model``'s update (``None``: it can)."""
        if getattr(model, "use_sde", False):
            return "gSDE (use_sde=True)"
        actor, critic = getattr(model, "actor", None), getattr(model, "critic", None)
        if actor is None or critic is None:
            return "the model has no actor/critic"
        for name, net in (("actor", actor), ("critic", critic)):
            if any(True for _ in net.features_extractor.parameters()):
                return f"the {name}'s features extractor has parameters"
        if getattr(model, "batch_norm_stats", None):
            return "batch normalisation"
        if not isinstance(actor.mu, nn.Linear) or not isinstance(actor.log_std, nn.Linear):
            return "the actor's mean/log-std heads are not Linear layers"
        checks = [_layers(actor.latent_pi), *(_layers(q) for q in critic.q_networks)]
        for check in checks:
            if isinstance(check, str):
                return check
        shapes = {
            tuple((lin.in_features, lin.out_features) for lin in linears)
            for linears, _ in checks[1:]  # type: ignore[misc]
        }
        if len(shapes) != 1:
            return "the critics differ in shape"
        if any(lin.bias is None for linears, _ in checks[1:] for lin in linears):  # type: ignore[misc]
            return "a critic layer has no bias"
        return None

    # --- the networks, read off the model ------------------------------------------------
    def _build(self) -> None:
        m = self.model
        key = (id(m.actor), id(m.critic), id(m.critic_target), id(m.actor.optimizer),
               id(m.critic.optimizer), id(m.ent_coef_optimizer))  # fmt: skip
        if key == self._built_for:
            return
        actor = m.actor
        linears, acts = _layers(actor.latent_pi)  # type: ignore[misc]
        self._latent = _MLP(linears, acts)
        self._critic = _Ensemble([_layers(q) for q in m.critic.q_networks])  # type: ignore[misc]
        self._target = _Ensemble([_layers(q) for q in m.critic_target.q_networks])  # type: ignore[misc]
        self._critic_params = list(m.critic.parameters())
        self._target_params = list(m.critic_target.parameters())
        for opt in (actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer):
            if opt is not None:
                _use_fused_kernels(opt, m.device)
        self._built_for = key

    def _features(self, net: nn.Module, obs: Any) -> th.Tensor:
        return net.extract_features(obs, net.features_extractor)

    def _policy(self, obs: Any) -> tuple[th.Tensor, th.Tensor]:
        """Squashed-Gaussian actions ``[B, a]`` and their log-probabilities ``[B, 1]``
        (SB3's ``SquashedDiagGaussianDistribution``; the noise drawn as torch's ``Normal``
        does, from the global generator)."""
        actor = self.model.actor
        latent = self._latent(self._features(actor, obs))
        mean = th.addmm(actor.mu.bias, latent, actor.mu.weight.t())
        log_std = th.addmm(actor.log_std.bias, latent, actor.log_std.weight.t())
        log_std = log_std.clamp(-20.0, 2.0)  # SB3's LOG_STD_MIN, LOG_STD_MAX
        eps = th.empty_like(mean).normal_()
        gaussian = th.addcmul(mean, eps, log_std.exp())
        action = th.tanh(gaussian)
        # log N(g; mean, std) = -eps^2 / 2 - log std - log sqrt(2 pi), minus the tanh Jacobian
        log_prob = (
            (-0.5 * eps.square() - log_std - _HALF_LOG_2PI).sum(dim=1)
            - th.log(1.0 - action.square() + 1e-6).sum(dim=1)
        )
        return action, log_prob.unsqueeze(1)

    # --- the update ----------------------------------------------------------------------
    def run(
        self, sample: Callable[[], ReplayBufferSamples], gradient_steps: int
    ) -> dict[str, float]:
        """
        ``gradient_steps`` updates, each on the minibatch ``sample()`` returns.

        :param sample: Returns the next minibatch (``observations``, ``actions`` in the
            [-1, 1] scale, ``next_observations``, ``dones`` the true terminations
            ``[B, 1]``, ``rewards`` ``[B, 1]``, optional ``discounts``)
        :param gradient_steps: Number of updates
        :return: The means over the updates of SB3's logged values (``ent_coef``,
            ``actor_loss``, ``critic_loss``, ``ent_coef_loss`` when it is learned)
        """
        self._build()
        m = self.model
        actor_opt, critic_opt, ent_opt = m.actor.optimizer, m.critic.optimizer, m.ent_coef_optimizer
        log_alpha = m.log_ent_coef if ent_opt is not None else None
        target_entropy = float(m.target_entropy) if log_alpha is not None else 0.0
        logs: dict[str, list[th.Tensor]] = {"ent_coef": [], "actor_loss": [], "critic_loss": []}
        if log_alpha is not None:
            logs["ent_coef_loss"] = []
        for step in range(gradient_steps):
            batch = sample()
            discounts = m.gamma if batch.discounts is None else batch.discounts
            actions_pi, log_prob = self._policy(batch.observations)
            if log_alpha is not None:
                alpha = log_alpha.detach().exp()
                # d/dlog_alpha of -(log_alpha * (log_prob + target).detach()).mean()
                shift = log_prob.detach().mean() + target_entropy
                logs["ent_coef_loss"].append(-(log_alpha.detach() * shift).sum())
                ent_opt.zero_grad()
                log_alpha.grad = (-shift).expand_as(log_alpha).clone()
                ent_opt.step()
            else:
                alpha = m.ent_coef_tensor
            logs["ent_coef"].append(alpha.reshape(()))
            with th.no_grad():
                next_actions, next_log_prob = self._policy(batch.next_observations)
                target_in = th.cat([self._features(m.critic_target, batch.next_observations),
                                    next_actions], dim=1)  # fmt: skip
                next_q = self._target(target_in, self._target.stacked(grad=False))
                next_q = next_q.min(dim=0).values - alpha * next_log_prob
                target_q = th.addcmul(batch.rewards, 1 - batch.dones, discounts * next_q)
            obs_features = self._features(m.critic, batch.observations)
            critic_in = th.cat([obs_features, batch.actions], dim=1)
            current_q = self._critic(critic_in, self._critic.stacked(grad=True))
            # 0.5 * sum_i mean((Q_i - target)^2), as SB3's sum of F.mse_loss
            critic_loss = 0.5 * (current_q - target_q.unsqueeze(0)).square().mean(dim=(1, 2)).sum()
            logs["critic_loss"].append(critic_loss.detach())
            critic_opt.zero_grad()
            critic_loss.backward()
            critic_opt.step()
            # the actor's loss through the updated critics, their weights held fixed
            pi_in = th.cat([obs_features.detach(), actions_pi], dim=1)
            q_pi = self._critic(pi_in, self._critic.stacked(grad=False))
            actor_loss = (alpha * log_prob - q_pi.min(dim=0).values).mean()
            logs["actor_loss"].append(actor_loss.detach())
            actor_opt.zero_grad()
            actor_loss.backward()
            actor_opt.step()
            if step % m.target_update_interval == 0:
                with th.no_grad():
                    th._foreach_lerp_(self._target_params, self._critic_params, m.tau)
        return {k: float(th.stack(v).mean()) for k, v in logs.items() if v}


class EagerSACUpdate:
    """
    SAC's gradient step as stable-baselines3 2.9's ``SAC.train`` writes it (any SAC model:
    gSDE, batch normalisation, feature extractors with parameters), behind
    :class:`FusedSACUpdate`'s ``run``.

    :param model: The SAC model whose update this runs
    """

    def __init__(self, model: Any) -> None:
        self.model = model

    def run(
        self, sample: Callable[[], ReplayBufferSamples], gradient_steps: int
    ) -> dict[str, float]:
        """Same contract as :meth:`FusedSACUpdate.run`."""
        m = self.model
        logs: dict[str, list[float]] = {"ent_coef": [], "actor_loss": [], "critic_loss": []}
        for step in range(gradient_steps):
            batch = sample()
            # n-step rows discount by gamma ** n (fewer where the episode ended first)
            discounts = m.gamma if batch.discounts is None else batch.discounts
            if m.use_sde:  # log_std may have changed since the last step
                m.actor.reset_noise()
            actions_pi, log_prob = m.actor.action_log_prob(batch.observations)
            log_prob = log_prob.reshape(-1, 1)
            # the entropy coefficient (alpha): learned on log(alpha), detached elsewhere
            if m.ent_coef_optimizer is not None and m.log_ent_coef is not None:
                ent_coef = th.exp(m.log_ent_coef.detach())
                ent_coef_loss = -(m.log_ent_coef * (log_prob + m.target_entropy).detach()).mean()
                logs.setdefault("ent_coef_loss", []).append(ent_coef_loss.item())
                m.ent_coef_optimizer.zero_grad()
                ent_coef_loss.backward()
                m.ent_coef_optimizer.step()
            else:
                ent_coef = m.ent_coef_tensor
            logs["ent_coef"].append(ent_coef.item())
            # the soft TD target: min over the target critics, minus alpha * log pi
            with th.no_grad():
                next_actions, next_log_prob = m.actor.action_log_prob(batch.next_observations)
                next_q = th.cat(m.critic_target(batch.next_observations, next_actions), dim=1)
                next_q, _ = th.min(next_q, dim=1, keepdim=True)
                next_q = next_q - ent_coef * next_log_prob.reshape(-1, 1)
                target_q = batch.rewards + (1 - batch.dones) * discounts * next_q
            # the critics' regression on the buffer's actions
            current_q = m.critic(batch.observations, batch.actions)
            critic_loss = 0.5 * sum(F.mse_loss(q, target_q) for q in current_q)
            assert isinstance(critic_loss, th.Tensor)
            logs["critic_loss"].append(critic_loss.item())
            m.critic.optimizer.zero_grad()
            critic_loss.backward()
            m.critic.optimizer.step()
            # the actor: alpha * log pi - min_i Q_i at its own (reparametrised) actions
            q_pi = th.cat(m.critic(batch.observations, actions_pi), dim=1)
            min_q_pi, _ = th.min(q_pi, dim=1, keepdim=True)
            actor_loss = (ent_coef * log_prob - min_q_pi).mean()
            logs["actor_loss"].append(actor_loss.item())
            m.actor.optimizer.zero_grad()
            actor_loss.backward()
            m.actor.optimizer.step()
            if step % m.target_update_interval == 0:
                polyak_update(m.critic.parameters(), m.critic_target.parameters(), m.tau)
                # running statistics are copied, not averaged (SB3 issue 996)
                polyak_update(m.batch_norm_stats, m.batch_norm_stats_target, 1.0)
        return {k: float(sum(v) / len(v)) for k, v in logs.items() if v}
