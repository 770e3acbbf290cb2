"""A learned next-state (and optionally reward) model over a :class:`GaussianEnsemble`.

:class:`DynamicsModel` adds what the raw ensemble lacks for control: the task's observation
preprocessing (angles -> sin/cos) on inputs, input/target normalisation whose statistics are
buffers refit at every :meth:`~DynamicsModel.fit`, delta targets (``next_obs - obs``), an
optional learned reward output (MBPO needs it; PETS scores with the task's known reward), and
next-state sampling for particles under the propagation schemes of the reference text:
``"ts1"``, ``"tsinf"`` and ``"expectation"``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import os
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, ClassVar

import torch
from torch import Tensor, nn

from torchrl_mbrl._common.config import spawn_seeds
from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl._common.serialization import load_checkpoint, save_checkpoint
from torchrl_mbrl.models.config import EnsembleConfig
from torchrl_mbrl.models.ensemble import GaussianEnsemble
from torchrl_mbrl.models.training import EnsembleTrainer, FitReport, check_finite

if TYPE_CHECKING:
    from tensordict.nn import TensorDictModule

    from torchrl_mbrl.envs.tasks import Task

__all__ = ["PROPAGATIONS", "DynamicsModel", "DynamicsPrediction"]

PROPAGATIONS = ("ts1", "tsinf", "expectation")


@dataclasses.dataclass
class DynamicsPrediction:
    """Predictive moments of the next observation (and reward) over the elite members.

    All variances are in the environment's units. ``aleatoric_var`` is the mean of the member
    variances, ``epistemic_var`` the variance of the member means; they stay separate.

    Attributes:
        next_obs_mean (Tensor): `[B, o]`.
        aleatoric_var (Tensor): `[B, o]`.
        epistemic_var (Tensor): `[B, o]`.
        total_var (Tensor): `[B, o]`.
        member_next_obs_mean (Tensor): `[E_elite, B, o]`.
        reward_mean (Tensor, optional): `[B]` (``learn_reward=True`` only).
        reward_aleatoric_var (Tensor, optional): `[B]`.
        reward_epistemic_var (Tensor, optional): `[B]`.
    """

    next_obs_mean: Tensor
    aleatoric_var: Tensor
    epistemic_var: Tensor
    total_var: Tensor
    member_next_obs_mean: Tensor
    reward_mean: Tensor | None = None
    reward_aleatoric_var: Tensor | None = None
    reward_epistemic_var: Tensor | None = None


class _DynamicsStep(nn.Module):
    """``(observation, action[, member]) -> (next_observation[, reward], member)``."""

    def __init__(self, model: DynamicsModel, propagation: str, generator: torch.Generator | None):
        super().__init__()
        self.model = model
        self.propagation = propagation
        self.generator = generator

    def forward(
        self, observation: Tensor, action: Tensor, member: Tensor | None = None
    ) -> tuple[Tensor, ...]:
        next_obs, reward, member = self.model.sample(
            observation, action, member, propagation=self.propagation, generator=self.generator
        )
        if reward is None:
            return next_obs, member
        return next_obs, reward.unsqueeze(-1), member

_ENSEMBLE = EnsembleConfig()  # the defaults of num_members / num_elites / hidden_sizes


class DynamicsModel(nn.Module):
    """Probabilistic ensemble model of ``p(next_obs, [reward] | obs, action)``.

    Inputs are ``[task.obs_preprocess(obs), action]``, standardised with the statistics of the
    last :meth:`fit`; targets are ``[next_obs - obs, (reward)]``, standardised likewise. The
    ensemble predicts a diagonal Gaussian per member over the standardised targets.

    Args:
        obs_dim (int): observation size ``o``.
        action_dim (int): action size ``a`` (actions in the env's own units).

    Keyword Args:
        num_members (int): ensemble size (default 7, :class:`EnsembleConfig`'s).
        num_elites (int): members used for prediction and sampling (default 5).
        hidden_sizes (Sequence[int]): hidden widths (default ``(200,) * 4``).
        learn_reward (bool): also model the reward as an extra output (default False).
        task (Task, optional): supplies ``obs_preprocess`` (angles -> sin/cos); must match
            ``obs_dim``/``action_dim``.
        device: where parameters, buffers and sampling happen (CPU default).
        seed (int, optional): seeds the weights, the trainer and the sampling generator.
        trainer_kwargs (dict, optional): forwarded to :class:`EnsembleTrainer`.
        ensemble_kwargs (dict, optional): forwarded to :class:`GaussianEnsemble`.
        sample_dtype (torch.dtype, optional): run :meth:`sample`'s ensemble calls under
            ``torch.autocast`` in this dtype (e.g. ``torch.bfloat16``: about 1.5-2x faster on
            CPUs with AVX512-BF16/AMX, errors ~1e-2 of a target's std); ``None`` keeps float32.
            Training and :meth:`predict` stay in float32.

    Examples:
        >>> model = DynamicsModel(3, 1, num_members=3, num_elites=2, hidden_sizes=(32,), seed=0,
        ...                       trainer_kwargs={"max_epochs": 2, "min_steps": 0})
        >>> obs, act = torch.randn(100, 3), torch.randn(100, 1)
        >>> report = model.fit(obs, act, obs + 0.1 * act)
        >>> member = model.sample_members((4, 20))
        >>> next_obs, reward, member = model.sample(obs[:80].reshape(4, 20, 3),
        ...                                         act[:80].reshape(4, 20, 1), member)
        >>> next_obs.shape, reward, member.shape
        (torch.Size([4, 20, 3]), None, torch.Size([4, 20]))
    """

    #: The propagation modes :meth:`sample` implements (``ModelEnv`` validates against it).
    propagations: ClassVar[tuple[str, ...]] = PROPAGATIONS

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        *,
        num_members: int = _ENSEMBLE.num_members,
        num_elites: int = _ENSEMBLE.num_elites,
        hidden_sizes: Sequence[int] = _ENSEMBLE.hidden_sizes,
        learn_reward: bool = False,
        task: Task | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
        trainer_kwargs: dict[str, Any] | None = None,
        ensemble_kwargs: dict[str, Any] | None = None,
        sample_dtype: torch.dtype | None = None,
    ) -> None:
        super().__init__()
        self._init_kwargs: dict[str, Any] = dict(
            obs_dim=int(obs_dim), action_dim=int(action_dim), num_members=int(num_members),
            num_elites=int(num_elites), hidden_sizes=[int(h) for h in hidden_sizes],
            learn_reward=bool(learn_reward), trainer_kwargs=dict(trainer_kwargs or {}),
            ensemble_kwargs=dict(ensemble_kwargs or {}),
            sample_dtype=None if sample_dtype is None else str(sample_dtype).split(".")[-1],
        )
        if sample_dtype not in (None, torch.float32, torch.bfloat16, torch.float16):
            raise ValueError(
                f"sample_dtype must be None, float32, bfloat16 or float16, got {sample_dtype}."
            )
        self.sample_dtype = None if sample_dtype == torch.float32 else sample_dtype
        if task is not None and (task.obs_dim != obs_dim or task.action_dim != action_dim):
            raise ValueError(
                f"task {task.env_id} has obs_dim={task.obs_dim}, action_dim={task.action_dim} "
                f"but the model was given obs_dim={obs_dim}, action_dim={action_dim}."
            )
        self.obs_dim = int(obs_dim)
        self.action_dim = int(action_dim)
        self.learn_reward = bool(learn_reward)
        self.task = task
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        if seed is None:
            seed = int(torch.randint(2**31, ()).item())
        self.seed = int(seed)
        self._init_kwargs["seed"] = self.seed
        # independent streams for the weights, the trainer (bootstrap, batches) and sampling
        seeds = spawn_seeds(self.seed, ["weights", "trainer", "sampling"])
        pre_dim = task.preprocessed_obs_dim if task is not None else self.obs_dim
        self.in_features = pre_dim + self.action_dim
        self.out_features = self.obs_dim + int(self.learn_reward)
        kwargs = dict(ensemble_kwargs or {})
        self.ensemble = GaussianEnsemble(
            self.in_features,
            self.out_features,
            num_members,
            hidden_sizes,
            num_elites=num_elites,
            device=self.device,
            seed=seeds["weights"],
            **kwargs,
        )
        self.num_members = self.ensemble.num_members
        self.trainer = EnsembleTrainer(
            self.ensemble, seed=seeds["trainer"], **dict(trainer_kwargs or {})
        )
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(seeds["sampling"])
        f = {"device": self.device}
        self.register_buffer("input_mean", torch.zeros(self.in_features, **f))
        self.register_buffer("input_std", torch.ones(self.in_features, **f))
        self.register_buffer("target_mean", torch.zeros(self.out_features, **f))
        self.register_buffer("target_std", torch.ones(self.out_features, **f))
        self.last_report: FitReport | None = None

    # ------------------------------------------------------------------------------------
    @property
    def elite_indices(self) -> Tensor:
        """Long `[num_elites]` elite member ids (all members before the first fit)."""
        return self.ensemble.elite_indices

    def _check_pair(self, obs: Tensor, action: Tensor) -> None:
        if obs.shape[-1] != self.obs_dim or action.shape[-1] != self.action_dim:
            raise ValueError(
                f"DynamicsModel expects obs [..., {self.obs_dim}] and action "
                f"[..., {self.action_dim}], got {tuple(obs.shape)} and {tuple(action.shape)}."
            )
        if obs.shape[:-1] != action.shape[:-1]:
            raise ValueError(
                f"obs and action need the same leading dims, got {tuple(obs.shape)} and "
                f"{tuple(action.shape)}; expand the action to the particles first."
            )

    def _raw_inputs(self, obs: Tensor, action: Tensor) -> Tensor:
        pre = self.task.obs_preprocess(obs) if self.task is not None else obs
        return torch.cat([pre, action.to(pre.dtype)], dim=-1)

    def _norm_inputs(self, obs: Tensor, action: Tensor) -> Tensor:
        return (self._raw_inputs(obs, action) - self.input_mean) / self.input_std

    # ------------------------------------------------------------------------------------
    def fit(
        self,
        obs: Tensor,
        action: Tensor,
        next_obs: Tensor,
        reward: Tensor | None = None,
        *,
        holdout: tuple[Tensor, ...] | None = None,
        **fit_kwargs: Any,
    ) -> FitReport:
        """Refit the normalisation statistics and train the ensemble on the transitions.

        Args:
            obs (Tensor): `[N, o]`.
            action (Tensor): `[N, a]`.
            next_obs (Tensor): `[N, o]`.
            reward (Tensor, optional): `[N]` (required when ``learn_reward=True``).
            holdout (tuple, optional): ``(obs, action, next_obs[, reward])`` held-out
                transitions for early stopping and elites instead of a random split.
            **fit_kwargs: forwarded to :meth:`EnsembleTrainer.fit` (``max_epochs``,
                ``progress``, ...).

        Returns:
            FitReport; its NLL/MSE are in standardised target units. Also stored as
            :attr:`last_report`.
        """
        if "holdout_inputs" in fit_kwargs or "holdout_targets" in fit_kwargs:
            raise ValueError(
                "DynamicsModel.fit takes holdout=(obs, action, next_obs[, reward]) in env units, "
                "not holdout_inputs/holdout_targets."
            )
        max_epochs = fit_kwargs.get("max_epochs")
        if max_epochs is not None and int(max_epochs) < 0:
            raise ValueError(f"max_epochs must be >= 0, got {max_epochs}.")
        inputs, targets = self._transitions(obs, action, next_obs, reward)
        if inputs.shape[0] < 2:
            raise ValueError(
                f"DynamicsModel.fit needs at least 2 transitions, got {inputs.shape[0]}; collect "
                "more data before the first fit."
            )
        with torch.no_grad():
            for buf_mean, buf_std, data in (
                (self.input_mean, self.input_std, inputs),
                (self.target_mean, self.target_std, targets),
            ):
                std = data.std(0) if data.shape[0] > 1 else torch.ones_like(data[0])
                # A constant column carries no information; scale 1 keeps it finite off-data.
                std = torch.where(std < 1e-6, torch.ones_like(std), std)
                buf_mean.copy_(data.mean(0))
                buf_std.copy_(std)
        if holdout is not None:
            if len(holdout) not in (3, 4):
                raise ValueError("holdout must be (obs, action, next_obs[, reward]).")
            hold_in, hold_tg = self._transitions(*holdout)
            fit_kwargs["holdout_inputs"] = (hold_in - self.input_mean) / self.input_std
            fit_kwargs["holdout_targets"] = (hold_tg - self.target_mean) / self.target_std
        report = self.trainer.fit(
            (inputs - self.input_mean) / self.input_std,
            (targets - self.target_mean) / self.target_std,
            **fit_kwargs,
        )
        self.last_report = report
        if not (math.isfinite(report.holdout_nll) and math.isfinite(report.train_nll)):
            seen = [inputs, targets] + ([hold_in, hold_tg] if holdout is not None else [])
            scale = max(float(t.abs().max()) for t in seen)
            warnings.warn(
                f"DynamicsModel.fit: holdout NLL {report.holdout_nll} / train NLL "
                f"{report.train_nll}: not finite; the largest input/target magnitude is "
                f"{scale:.3g}. Rows far outside the rest of the data (e.g. a 1e30 glitch) or a "
                "holdout unlike the training rows make the model useless there: drop them.",
                RuntimeWarning,
                stacklevel=2,
            )
        return report

    def _transitions(
        self, obs: Tensor, action: Tensor, next_obs: Tensor, reward: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        # Checked raw model inputs [N, in] and targets [N, out] (deltas, then reward).
        obs, action, next_obs = (torch.as_tensor(t) for t in (obs, action, next_obs))
        if obs.dim() != 2 or action.dim() != 2 or next_obs.shape != obs.shape:
            raise ValueError(
                f"fit expects obs [N, {self.obs_dim}], action [N, {self.action_dim}], next_obs "
                f"[N, {self.obs_dim}]; got {tuple(obs.shape)}, {tuple(action.shape)}, "
                f"{tuple(next_obs.shape)}."
            )
        self._check_pair(obs, action)
        for name, t in (("obs", obs), ("action", action), ("next_obs", next_obs)):
            check_finite(name, t)
        if self.learn_reward:
            if reward is None:
                raise ValueError("learn_reward=True: pass reward [N] to fit.")
            reward = torch.as_tensor(reward).reshape(-1)
            if reward.shape[0] != obs.shape[0]:
                raise ValueError(f"reward must be [N={obs.shape[0]}], got {tuple(reward.shape)}.")
            check_finite("reward", reward)
        dev, dtype = self.input_mean.device, self.input_mean.dtype
        obs, action, next_obs = (t.to(dev, dtype) for t in (obs, action, next_obs))
        inputs = self._raw_inputs(obs, action)
        targets = next_obs - obs
        if self.learn_reward:
            targets = torch.cat([targets, reward.to(dev, dtype).unsqueeze(-1)], dim=-1)
        return inputs, targets

    # ------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(
        self, obs: Tensor, action: Tensor, *, allow_nonfinite: bool = False
    ) -> DynamicsPrediction:
        """Next-observation (and reward) mixture moments for `[B, o]`, `[B, a]` inputs.

        Raises:
            NonFiniteError: a predicted moment is NaN/inf (the message names the cause:
                non-finite weights, inputs, or an overflow far from the data), unless
                ``allow_nonfinite=True`` (the caller filters such rows itself).
        """
        self._check_pair(obs, action)
        if obs.dim() != 2:
            raise ValueError(f"predict expects obs [B, {self.obs_dim}], got {tuple(obs.shape)}.")
        pred = self.ensemble.predict(self._norm_inputs(obs, action))
        if not allow_nonfinite and not torch.isfinite(pred.mean + pred.total_var).all():
            self._raise_nonfinite("predict", obs, action)
        std, mu = self.target_std, self.target_mean
        var_scale = std.pow(2)
        mean = pred.mean * std + mu
        member_mean = pred.member_mean * std + mu
        ale = pred.aleatoric_var * var_scale
        epi = pred.epistemic_var * var_scale
        o = self.obs_dim
        out = DynamicsPrediction(
            next_obs_mean=obs + mean[..., :o],
            aleatoric_var=ale[..., :o],
            epistemic_var=epi[..., :o],
            total_var=(ale + epi)[..., :o],
            member_next_obs_mean=obs + member_mean[..., :o],
        )
        if self.learn_reward:
            out.reward_mean = mean[..., o]
            out.reward_aleatoric_var = ale[..., o]
            out.reward_epistemic_var = epi[..., o]
        return out

    def sample_members(
        self, batch_shape: Sequence[int] | torch.Size, generator: torch.Generator | None = None
    ) -> Tensor:
        """Elite member ids drawn uniformly per row, long `[*batch_shape]`."""
        elites = self.elite_indices
        g = self.generator if generator is None else generator
        pick = torch.randint(elites.numel(), tuple(batch_shape), generator=g, device=elites.device)
        return elites[pick]

    def _grouped_forward(self, x: Tensor, member: Tensor) -> tuple[Tensor, Tensor]:
        # Sort rows by member and pad them into [S, n_max, in] for the S members present, so
        # the cost is one batched call over ~N rows rather than E x N.
        num = self.num_members
        counts = torch.bincount(member, minlength=num)
        present = torch.nonzero(counts).flatten()
        n_max = int(counts.max())
        slot_of = torch.full((num,), -1, dtype=torch.long, device=x.device)
        slot_of[present] = torch.arange(present.numel(), device=x.device)
        order = torch.argsort(member, stable=True)
        m_sorted = member[order]
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(member.numel(), device=x.device) - starts[m_sorted]
        slot = slot_of[m_sorted]
        padded = x.new_zeros(present.numel(), n_max, x.shape[-1])
        padded[slot, pos] = x[order]
        members = None if present.numel() == num else present
        mean_p, log_var_p = self.ensemble(padded, members)
        mean = torch.empty(member.numel(), self.out_features, device=x.device, dtype=mean_p.dtype)
        log_var = torch.empty(mean.shape, device=x.device, dtype=log_var_p.dtype)
        mean[order] = mean_p[slot, pos]
        log_var[order] = log_var_p[slot, pos]
        return mean, log_var

    def _precision(
        self, device: torch.device, dtype: torch.dtype | None = None
    ) -> contextlib.AbstractContextManager:
        # ``dtype`` (a caller's per-call choice) wins over ``sample_dtype``; with neither, open
        # no autocast region, so a caller's own autocast applies.
        dtype = self.sample_dtype if dtype is None else dtype
        if dtype is None or dtype == torch.float32:
            return contextlib.nullcontext()
        return torch.autocast(device.type, dtype=dtype)

    @torch.no_grad()
    def sample(
        self,
        obs: Tensor,
        action: Tensor,
        member: Tensor | None = None,
        *,
        propagation: str = "tsinf",
        generator: torch.Generator | None = None,
        deterministic: bool = False,
        dtype: torch.dtype | None = None,
        allow_nonfinite: bool = False,
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """Sample next observations for particles.

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]`, same leading dims.
            member (Tensor, optional): long `[...]`, the member of each row (``"tsinf"``); drawn
                from the elites when ``None``.
            propagation (str): ``"tsinf"`` keeps ``member``; ``"ts1"`` draws a fresh elite
                member per row (``member`` ignored); ``"expectation"`` returns the mean of the
                elite mixture (the moment-matched mixture mean: mean of member means, no
                sampling noise; ``member`` is passed through).
            generator (torch.Generator, optional): noise and member draws (default: the model's
                own seeded generator, on the model's device).
            deterministic (bool): use the member mean instead of sampling aleatoric noise.
            dtype (torch.dtype, optional): compute dtype of this call's ensemble matmuls
                (e.g. ``torch.bfloat16``, under ``torch.autocast``); default ``sample_dtype``.
                Outputs are float32 either way.
            allow_nonfinite (bool): return NaN/inf rows instead of raising (for a caller that
                cuts them itself and counts them, e.g. MBPO's branch rollouts).

        Returns:
            ``(next_obs [..., o], reward [...] or None, member [...])``.

        Raises:
            NonFiniteError: a sampled row is NaN/inf and ``allow_nonfinite`` is False; the
                message names the cause (non-finite weights, inputs, or an overflow). The check
                is one ``isfinite(...).all()`` over the `[N, out]` output per call.

        Note:
            ``"tsinf"``/``"ts1"`` evaluate each row with its own member only: rows are grouped
            by member into one `[E, n, in]` call, so the cost is ~one ensemble pass over the
            ``N`` rows. ``"expectation"`` needs every elite on every row (``E_elite x N``).
        """
        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}.")
        self._check_pair(obs, action)
        batch = obs.shape[:-1]
        g = self.generator if generator is None else generator
        flat_obs = obs.reshape(-1, self.obs_dim)
        x = self._norm_inputs(flat_obs, action.reshape(-1, self.action_dim))
        if propagation == "ts1" or member is None:
            member = self.sample_members(batch, g)
        elif member.shape != batch:
            raise ValueError(
                f"member must have the leading shape of obs {tuple(batch)}, got "
                f"{tuple(member.shape)}."
            )
        with self._precision(x.device, dtype):
            if propagation == "expectation":
                mean, log_var = self.ensemble(x, self.elite_indices)
            else:
                mean, log_var = self._grouped_forward(x, member.reshape(-1).to(x.device))
        mean, log_var = mean.float(), log_var.float()
        if propagation == "expectation":
            out = mean.mean(0)
        elif deterministic or self.ensemble.deterministic:
            out = mean
        else:
            noise = torch.randn(mean.shape, generator=g, device=mean.device, dtype=mean.dtype)
            out = mean + torch.exp(0.5 * log_var) * noise
        if not allow_nonfinite and not torch.isfinite(out).all():
            self._raise_nonfinite("sample", flat_obs, action)
        next_obs, reward = self._denormalise(flat_obs, out, obs.shape)
        return next_obs, reward, member

    def _raise_nonfinite(self, where: str, obs: Tensor, action: Tensor) -> None:
        # Only on the failure path: find what made the output non-finite.
        bad = [n for n, p in self.named_parameters() if not torch.isfinite(p).all()]
        bad += [n for n, b in self.named_buffers() if b.is_floating_point()
                and not torch.isfinite(b).all()]
        if bad:
            cause = (
                f"the model has non-finite weights/statistics ({', '.join(bad[:4])}); refit it "
                "or load a good checkpoint"
            )
        elif not (torch.isfinite(obs).all() and torch.isfinite(action).all()):
            cause = "its inputs (obs/action) hold NaN/inf; the caller passed a non-finite state"
        else:
            cause = (
                "its weights and inputs are finite, so the output overflowed: the inputs lie far "
                "outside the training data (largest |obs| "
                f"{float(obs.abs().max()):.3g}, |action| {float(action.abs().max()):.3g})"
            )
        raise NonFiniteError(f"DynamicsModel.{where} produced NaN/inf: {cause}.")

    @torch.no_grad()
    def elite_mean_step(
        self, obs: Tensor, action: Tensor, *, dtype: torch.dtype | None = None
    ) -> tuple[Tensor, Tensor | None, Tensor]:
        """The elites' mixture-mean prediction and their disagreement, without sampling.

        Every elite member evaluates every row (cost ``E_elite x N`` rows), so the spread of
        their means - the epistemic uncertainty of the step - comes with the prediction.

        Args:
            obs (Tensor): `[..., o]`.
            action (Tensor): `[..., a]`, same leading dims.
            dtype (torch.dtype, optional): compute dtype of the ensemble call (as in
                :meth:`sample`).

        Returns:
            ``(next_obs [..., o], reward [...] or None, disagreement [...])``: the mean of the
            elite members' means, and ``sqrt(mean_j Var_e[mu_e,j])`` over the ``o``
            next-observation dims in *normalised target units* (per-dim training std), so one
            number is comparable across dims and tasks (about 0 inside the data, order 1 far
            from it).
        """
        self._check_pair(obs, action)
        batch = obs.shape[:-1]
        flat_obs = obs.reshape(-1, self.obs_dim)
        x = self._norm_inputs(flat_obs, action.reshape(-1, self.action_dim))
        with self._precision(x.device, dtype):
            member_mean, _ = self.ensemble(x, self.elite_indices)  # [E_el, N, out]
        member_mean = member_mean.float()
        spread = member_mean[..., : self.obs_dim].var(dim=0, correction=0).mean(dim=-1)
        next_obs, reward = self._denormalise(flat_obs, member_mean.mean(0), obs.shape)
        return next_obs, reward, spread.sqrt().reshape(batch)

    def _denormalise(
        self, flat_obs: Tensor, out: Tensor, shape: torch.Size
    ) -> tuple[Tensor, Tensor | None]:
        # Normalised targets `[N, out]` -> (next_obs `shape`, reward `shape[:-1]` or None).
        out = out * self.target_std + self.target_mean
        next_obs = (flat_obs + out[:, : self.obs_dim]).reshape(shape)
        reward = out[:, self.obs_dim].reshape(shape[:-1]) if self.learn_reward else None
        return next_obs, reward

    # ------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the weights, normalisation, elites and constructor arguments to ``path``.

        The file holds only tensors and plain containers, written atomically with
        :func:`torchrl_mbrl._common.serialization.save_checkpoint`; :meth:`load` reads it with
        ``torch.load(..., weights_only=True)``, so it never runs code. The task is stored
        by its env id: :meth:`load` needs ``task=`` for a model built with one.

        Examples:
            >>> import tempfile, pathlib
            >>> model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,), seed=0)
            >>> path = model.save(pathlib.Path(tempfile.mkdtemp()) / "model.pt")
            >>> DynamicsModel.load(path).hidden_sizes
            (8,)
        """
        kwargs = dict(self._init_kwargs)
        ens = dict(kwargs["ensemble_kwargs"])
        act = ens.get("activation")
        if isinstance(act, type) and getattr(nn, act.__name__, None) is act:
            ens["activation"] = f"torch.nn.{act.__name__}"
        kwargs["ensemble_kwargs"] = ens
        state = {
            "init": kwargs,
            "task_env_id": None if self.task is None else self.task.env_id,
            "state_dict": {k: v.detach().cpu() for k, v in self.state_dict().items()},
            "optimizer": self.trainer.optimizer.state_dict(),
            "generators": {
                "sample": self.generator.get_state(),
                "sample_device": self.generator.device.type,
                "trainer": self.trainer.generator.get_state(),
            },
        }
        return save_checkpoint(state, path, kind="dynamics_model")

    @property
    def hidden_sizes(self) -> tuple[int, ...]:
        """The hidden widths the model was built with."""
        return tuple(self._init_kwargs["hidden_sizes"])

    @classmethod
    def load(
        cls,
        path: str | os.PathLike[str],
        *,
        task: Task | None = None,
        device: torch.device | str | None = None,
    ) -> DynamicsModel:
        """Rebuild a model written by :meth:`save` (safe: ``weights_only`` loading).

        Args:
            path (str or Path): the file.

        Keyword Args:
            task (Task, optional): required when the model was built with a task (its env id
                is checked against the saved one).
            device: where to put the model (default CPU).

        Raises:
            CheckpointError: truncated/corrupt file, a file that would run code, or another
                algorithm's file (the message names its loader).
        """
        state = load_checkpoint(
            path, kind="dynamics_model", loader="DynamicsModel.load",
            required=("init", "state_dict"),
        )
        kwargs = dict(state["init"])
        env_id = state.get("task_env_id")
        if task is None and env_id is not None:
            raise ValueError(
                f"{str(path)!r} is a model of task {env_id!r}: pass "
                f"task=torchrl_mbrl.envs.get_task({env_id!r}) to DynamicsModel.load (its "
                "standard_view() for a model of gymnasium's standard observation)."
            )
        if task is not None and env_id is not None and task.env_id != env_id:
            raise ValueError(f"the model was saved for task {env_id!r}, got task {task.env_id!r}.")
        ens = dict(kwargs.get("ensemble_kwargs") or {})
        act = ens.get("activation")
        if isinstance(act, str) and act.startswith("torch.nn."):
            ens["activation"] = getattr(nn, act.rsplit(".", 1)[-1])
        kwargs["ensemble_kwargs"] = ens
        dtype = kwargs.pop("sample_dtype", None)
        kwargs["sample_dtype"] = None if dtype is None else getattr(torch, dtype)
        model = cls(**kwargs, task=task, device=device)
        model.load_state_dict(state["state_dict"])
        if state.get("optimizer") is not None:
            model.trainer.optimizer.load_state_dict(state["optimizer"])
        gens = state.get("generators") or {}
        if "trainer" in gens:
            model.trainer.generator.set_state(gens["trainer"])
        if "sample" in gens and gens.get("sample_device") == model.generator.device.type:
            model.generator.set_state(gens["sample"])
        return model

    def as_tensordict_module(
        self,
        propagation: str = "tsinf",
        *,
        generator: torch.Generator | None = None,
        out_keys: Sequence[Any] | None = None,
    ) -> TensorDictModule:
        """This model as a :class:`~tensordict.nn.TensorDictModule`.

        In-keys ``"observation"``, ``"action"`` (and ``"member"`` for ``"tsinf"``); out-keys
        default to ``("next", "observation")``, ``("next", "reward")`` (``[..., 1]``, only with
        ``learn_reward``) and ``("next", "member")``.

        Examples:
            >>> from tensordict import TensorDict
            >>> model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,))
            >>> module = model.as_tensordict_module("ts1")
            >>> td = module(TensorDict({"observation": torch.zeros(5, 3),
            ...                         "action": torch.zeros(5, 1)}, batch_size=[5]))
            >>> td["next", "observation"].shape
            torch.Size([5, 3])
        """
        from tensordict.nn import TensorDictModule  # only here: keeps the models torchrl-free

        if propagation not in PROPAGATIONS:
            raise ValueError(f"propagation must be one of {PROPAGATIONS}, got {propagation!r}.")
        in_keys = ["observation", "action"] + (["member"] if propagation == "tsinf" else [])
        if out_keys is None:
            out_keys = [("next", "observation")]
            if self.learn_reward:
                out_keys.append(("next", "reward"))
            out_keys.append(("next", "member"))
        return TensorDictModule(
            _DynamicsStep(self, propagation, generator), in_keys=in_keys, out_keys=list(out_keys)
        )
