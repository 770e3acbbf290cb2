"""Training of a :class:`~torchrl_mbrl.models.GaussianEnsemble`: all members in one batched step.

The loss is the PETS one: per member, the Gaussian negative log-likelihood (mean over rows and
output dims), summed over members, plus the log-variance bound regulariser and per-layer weight
decay. Each member sees its own bootstrap resample of the training rows (switchable); a holdout
split drives per-member early stopping (each member keeps its own best weights) and the choice
of elites.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from typing import TYPE_CHECKING, Any

import torch
from torch import Tensor

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.models.metrics import calibration

if TYPE_CHECKING:
    from torchrl_mbrl.models.ensemble import GaussianEnsemble

__all__ = ["EnsembleTrainer", "FitReport", "check_finite"]

_LOG_2PI = math.log(2.0 * math.pi)


@dataclasses.dataclass
class FitReport:
    """What one :meth:`EnsembleTrainer.fit` did; losses are averages over the elite members.

    Attributes:
        train_nll (float): Gaussian NLL per output dim on the training rows (with the
            ``0.5 log 2 pi`` constant, so it is a proper density value).
        holdout_nll (float): the same on the holdout rows (on the training rows when there is
            no holdout).
        train_mse (float): mean squared error of the member means on the training rows.
        holdout_mse (float): the same on the holdout rows.
        epochs (int): epochs run.
        elites (list[int]): elite member indices, best first.
        member_holdout_nll (list[float]): per member, in member order.
        member_holdout_mse (list[float]): per member.
        num_train (int): training rows; num_holdout (int): holdout rows.
        grad_steps (int): optimiser steps taken.
        history (list[dict]): per holdout check ``{"epoch", "steps", "train_loss", "holdout_score",
            "member_holdout_score"}`` (the holdout metric, averaged over / per member).
        extra (dict): anything else (e.g. calibration filled in by
            :class:`~torchrl_mbrl.models.DynamicsModel`).
    """

    train_nll: float
    holdout_nll: float
    train_mse: float
    holdout_mse: float
    epochs: int
    elites: list[int]
    member_holdout_nll: list[float] = dataclasses.field(default_factory=list)
    member_holdout_mse: list[float] = dataclasses.field(default_factory=list)
    num_train: int = 0
    num_holdout: int = 0
    grad_steps: int = 0
    history: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Scalars for a log row (no history)."""
        out = {
            "train_nll": self.train_nll,
            "holdout_nll": self.holdout_nll,
            "train_mse": self.train_mse,
            "holdout_mse": self.holdout_mse,
            "epochs": self.epochs,
            "num_train": self.num_train,
            "num_holdout": self.num_holdout,
        }
        out.update({k: v for k, v in self.extra.items() if isinstance(v, (int, float))})
        return out


def check_finite(name: str, x: Tensor) -> None:
    """Raise :class:`~torchrl_mbrl._common.nonfinite.NonFiniteError` (a ``ValueError``) naming
    ``name``
    when ``x`` holds NaN or inf."""
    if not torch.isfinite(x).all():
        bad = (~torch.isfinite(x)).reshape(x.shape[0], -1).any(-1).nonzero().flatten()
        raise NonFiniteError(
            f"{name} contains NaN or inf in {bad.numel()} row(s) (first: {bad[:5].tolist()}); "
            "drop or fix those transitions before fitting."
        )


def gaussian_nll(mean: Tensor, log_var: Tensor, target: Tensor) -> Tensor:
    """Elementwise Gaussian NLL ``0.5 ((y - mu)^2 / var + log var + log 2 pi)``."""
    return 0.5 * ((target - mean).pow(2) * torch.exp(-log_var) + log_var + _LOG_2PI)


class EnsembleTrainer:
    """Fits a :class:`GaussianEnsemble` with bootstrap, holdout early stopping and elites.

    All members are trained in the same batched forward/backward: a minibatch is a
    `[E, batch_size, in]` tensor whose slice ``e`` is drawn from member ``e``'s own bootstrap
    resample. After every epoch each member is scored on the holdout rows; a member's weights
    are snapshotted when its score improves by more than ``min_rel_improvement``, training
    stops after ``patience`` epochs with no member improving (or at ``max_epochs``) and each
    member's best weights are restored. The ``num_elites`` best members on holdout become the
    model's :attr:`~GaussianEnsemble.elite_indices`.

    Consecutive :meth:`fit` calls continue from the current weights (warm start, as PETS and
    MBPO retrain).

    Args:
        model (GaussianEnsemble): the ensemble to train (in place).

    Keyword Args:
        lr (float): Adam learning rate (default 1e-3).
        batch_size (int): rows per member per step (default 256).
        holdout_ratio (float): share of rows held out (default 0.2); 0 uses the training rows
            for early stopping and elites.
        max_holdout (int): cap on holdout rows (default 5000).
        bootstrap (bool): per-member resampling with replacement (default True).
        max_epochs (int): epoch cap (default 300; a few thousand rows stop early well before).
        patience (int): epochs without improvement before stopping (default 10).
        min_rel_improvement (float): relative holdout improvement that counts (default 0.01).
        min_steps (int): optimiser steps to take before stopping is allowed (default 200), so
            that tiny datasets still train.
        eval_every (int, optional): check the holdout every this many optimiser steps (and at
            the end of each epoch), and count ``patience`` in checks (default ``None``: once
            per epoch, ``patience`` in epochs; an interval above one epoch is one epoch). On
            large datasets a warm refit then stops after ``patience * eval_every`` steps
            without improvement instead of ``patience`` full epochs: its cost follows what
            the new data changes, not the dataset's size.
        holdout_metric (str): ``"nll"`` (default) or ``"mse"`` for early stopping and elites;
            deterministic ensembles always use ``"mse"``.
        seed (int, optional): seeds the split, bootstrap and minibatch order.
        device: kept for symmetry; the trainer uses the model's device.

    Examples:
        >>> from torchrl_mbrl.models import GaussianEnsemble
        >>> model = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(16,), seed=0)
        >>> x = torch.linspace(-1, 1, 200)[:, None]
        >>> report = EnsembleTrainer(model, max_epochs=5, min_steps=0, seed=0).fit(x, x ** 2)
        >>> report.epochs, len(report.elites)
        (5, 3)
    """

    def __init__(
        self,
        model: GaussianEnsemble,
        *,
        lr: float = 1e-3,
        batch_size: int = 256,
        holdout_ratio: float = 0.2,
        max_holdout: int = 5000,
        bootstrap: bool = True,
        max_epochs: int = 300,
        patience: int = 10,
        min_rel_improvement: float = 0.01,
        min_steps: int = 200,
        holdout_metric: str = "nll",
        eval_every: int | None = None,
        seed: int | None = None,
        device: torch.device | str | None = None,
    ) -> None:
        if not 0.0 <= holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in [0, 1), got {holdout_ratio}.")
        if holdout_metric not in ("nll", "mse"):
            raise ValueError(f"holdout_metric must be 'nll' or 'mse', got {holdout_metric!r}.")
        if batch_size < 1 or max_epochs < 0 or patience < 1:
            raise ValueError("batch_size and patience must be >= 1 and max_epochs >= 0.")
        self.model = model
        self.lr = float(lr)
        self.batch_size = int(batch_size)
        self.holdout_ratio = float(holdout_ratio)
        self.max_holdout = int(max_holdout)
        self.bootstrap = bool(bootstrap)
        self.max_epochs = int(max_epochs)
        self.patience = int(patience)
        self.min_rel_improvement = float(min_rel_improvement)
        self.min_steps = int(min_steps)
        if eval_every is not None and int(eval_every) < 1:
            raise ValueError(f"eval_every must be a positive integer or None, got {eval_every}.")
        self.eval_every = None if eval_every is None else int(eval_every)
        self.holdout_metric = "mse" if model.deterministic else holdout_metric
        self.generator = torch.Generator()
        self.generator.manual_seed(
            int(seed) if seed is not None else int(torch.randint(2**62, ()).item())
        )
        self.optimizer = torch.optim.Adam(
            [p for p in model.parameters() if p.requires_grad], lr=self.lr
        )

    # ------------------------------------------------------------------------------------
    def _device(self) -> torch.device:
        return self.model.layers[0].weight.device

    def loss(self, inputs: Tensor, targets: Tensor) -> Tensor:
        """Training loss for `[E, B, in]` inputs and `[E, B, out]` targets (scalar)."""
        mean, log_var = self.model(inputs)
        if self.model.deterministic:
            data = (mean - targets).pow(2).mean((1, 2)).sum()
        else:
            data = gaussian_nll(mean, log_var, targets).mean((1, 2)).sum()
        return data + self.model.bound_regularizer() + self.model.weight_decay_loss()

    @torch.no_grad()
    def evaluate(self, inputs: Tensor, targets: Tensor, chunk: int = 8192) -> tuple[Tensor, Tensor]:
        """Per-member NLL and MSE (each `[E]`, means over rows and dims) on shared rows."""
        nll = torch.zeros(self.model.num_members, device=inputs.device)
        mse = torch.zeros_like(nll)
        for start in range(0, inputs.shape[0], chunk):
            x, y = inputs[start : start + chunk], targets[start : start + chunk]
            mean, log_var = self.model(x)
            err = (mean - y).pow(2)
            mse += err.sum((1, 2))
            if self.model.deterministic:
                nll += torch.full_like(nll, math.nan)
            else:
                nll += gaussian_nll(mean, log_var, y).sum((1, 2))
        n = inputs.shape[0] * targets.shape[-1]
        return nll / n, mse / n

    def bootstrap_indices(self, num_train: int) -> Tensor:
        """Long `[E, num_train]` training-row indices of each member (with replacement when
        ``bootstrap``, else every row once for every member)."""
        E = self.model.num_members
        if self.bootstrap:
            return torch.randint(num_train, (E, num_train), generator=self.generator)
        return torch.arange(num_train).expand(E, -1)

    def _check(self, inputs: Tensor, targets: Tensor) -> tuple[Tensor, Tensor]:
        m = self.model
        if inputs.dim() != 2 or targets.dim() != 2 or inputs.shape[0] != targets.shape[0]:
            raise ValueError(
                f"fit expects inputs [N, {m.in_features}] and targets [N, {m.out_features}], "
                f"got {tuple(inputs.shape)} and {tuple(targets.shape)}."
            )
        if inputs.shape[1] != m.in_features or targets.shape[1] != m.out_features:
            raise ValueError(
                f"the ensemble maps {m.in_features} -> {m.out_features} features, got inputs "
                f"{tuple(inputs.shape)} and targets {tuple(targets.shape)}."
            )
        if inputs.shape[0] < 2:
            raise ValueError(f"fit needs at least 2 rows, got {inputs.shape[0]}.")
        check_finite("inputs", inputs)
        check_finite("targets", targets)
        dtype = m.layers[0].weight.dtype
        return inputs.to(self._device(), dtype), targets.to(self._device(), dtype)

    def fit(
        self,
        inputs: Tensor,
        targets: Tensor,
        *,
        holdout_inputs: Tensor | None = None,
        holdout_targets: Tensor | None = None,
        max_epochs: int | None = None,
        progress: bool = False,
    ) -> FitReport:
        """Train on ``inputs`` `[N, in]` -> ``targets`` `[N, out]`.

        Args:
            inputs (Tensor): `[N, in]`.
            targets (Tensor): `[N, out]`.
            holdout_inputs (Tensor, optional): `[M, in]` an explicit holdout set; when given
                (with ``holdout_targets``), ``holdout_ratio`` is ignored.
            holdout_targets (Tensor, optional): `[M, out]` its targets.
            max_epochs (int, optional): overrides the trainer's cap for this call.
            progress (bool): show a tqdm bar over epochs.

        Returns:
            FitReport.

        Raises:
            ValueError: wrong shapes, or NaN/inf in the data.
        """
        inputs, targets = self._check(inputs, targets)
        g = self.generator
        dev = self._device()
        n = inputs.shape[0]
        if holdout_inputs is not None:
            if holdout_targets is None:
                raise ValueError("pass holdout_targets together with holdout_inputs.")
            hold_x, hold_y = self._check(holdout_inputs, holdout_targets)
            train_x, train_y = inputs, targets
        else:
            num_hold = min(int(n * self.holdout_ratio), self.max_holdout)
            perm = torch.randperm(n, generator=g).to(dev)
            if num_hold >= 1 and n - num_hold >= 2:
                hold_x, hold_y = inputs[perm[:num_hold]], targets[perm[:num_hold]]
                train_x, train_y = inputs[perm[num_hold:]], targets[perm[num_hold:]]
            else:
                hold_x, hold_y, train_x, train_y = inputs, targets, inputs, targets
                num_hold = 0
        has_holdout = hold_x is not train_x
        num_train = train_x.shape[0]
        E = self.model.num_members
        boot = self.bootstrap_indices(num_train).to(dev)
        batch_size = min(self.batch_size, num_train)

        def score() -> Tensor:
            nll, mse = self.evaluate(hold_x, hold_y)
            return nll if self.holdout_metric == "nll" else mse

        best = score()
        best_state = copy.deepcopy(self.model.state_dict())
        epochs_since = 0
        epochs = 0
        steps = 0
        history: list[dict[str, Any]] = []
        cap = self.max_epochs if max_epochs is None else int(max_epochs)
        if cap < 0:
            raise ValueError(f"max_epochs must be >= 0, got {max_epochs}.")
        epoch_iter: Any = range(cap)
        if progress:
            from tqdm.auto import tqdm

            epoch_iter = tqdm(epoch_iter, desc="ensemble fit", leave=False)
        self.model.train()
        running, nb = 0.0, 0

        def check(epoch: float) -> bool:
            # score the holdout, snapshot improved members; True when it is time to stop
            nonlocal best, epochs_since, running, nb
            current = score()
            improved = (best - current) / best.abs().clamp_min(1e-8) > self.min_rel_improvement
            if improved.any():
                self._snapshot_members(best_state, improved)
                best = torch.where(improved, current, best)
                epochs_since = 0
            else:
                epochs_since += 1
            history.append(
                {
                    "epoch": float(epoch),
                    "steps": float(steps),
                    "train_loss": running / max(nb, 1),
                    "holdout_score": float(current.mean()),
                    "member_holdout_score": current.tolist(),
                }
            )
            if progress:
                epoch_iter.set_postfix(
                    loss=f"{running / max(nb, 1):.3f}", holdout=f"{float(current.mean()):.3f}"
                )
            running, nb = 0.0, 0
            return epochs_since >= self.patience and steps >= self.min_steps

        # holdout checks every `every` minibatches and at the end of each epoch
        per_epoch = -(-num_train // batch_size)
        every = per_epoch if self.eval_every is None else min(self.eval_every, per_epoch)
        stop = False
        for _ in epoch_iter:
            order = torch.argsort(torch.rand(E, num_train, generator=g), dim=1).to(dev)
            idx_all = torch.gather(boot, 1, order)
            for i, start in enumerate(range(0, num_train, batch_size)):
                idx = idx_all[:, start : start + batch_size]
                loss = self.loss(train_x[idx], train_y[idx])
                self.optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self.optimizer.step()
                running += float(loss.detach())
                nb += 1
                steps += 1
                if (i + 1) % every == 0 or i == per_epoch - 1:
                    stop = check(epochs + (i + 1) / per_epoch)
                    if stop:
                        break
            epochs += 1
            if stop:
                break
        self._restore_members(best_state)
        self.model.eval()

        nll_h, mse_h = self.evaluate(hold_x, hold_y)
        rank_by = nll_h if self.holdout_metric == "nll" else mse_h
        elites = torch.argsort(rank_by)[: self.model.num_elites]
        self.model.set_elites(elites)
        nll_t, mse_t = self.evaluate(train_x, train_y)
        extra: dict[str, Any] = {}
        if not self.model.deterministic:
            # Coverage is invariant to a per-dimension affine map, so these hold in the
            # caller's units even when the targets were standardised.
            pred = self.model.predict(hold_x[:20000])
            extra.update(calibration(pred.mean, pred.total_var, hold_y[:20000]))
        return FitReport(
            train_nll=float(nll_t[elites].mean()),
            holdout_nll=float(nll_h[elites].mean()),
            train_mse=float(mse_t[elites].mean()),
            holdout_mse=float(mse_h[elites].mean()),
            epochs=epochs,
            elites=[int(i) for i in elites],
            member_holdout_nll=[float(v) for v in nll_h],
            member_holdout_mse=[float(v) for v in mse_h],
            num_train=num_train,
            num_holdout=hold_x.shape[0] if has_holdout else 0,
            grad_steps=steps,
            history=history,
            extra=extra,
        )

    # ------------------------------------------------------------------------------------
    def _member_tensors(self, state: dict[str, Tensor]) -> list[str]:
        # Every per-member tensor has the members on dim 0 (the ensemble layers); shared ones
        # (log-variance bounds, elite buffer) do not.
        E = self.model.num_members
        return [
            k
            for k, v in state.items()
            if k.startswith(("layers.",)) and v.dim() == 3 and v.shape[0] == E
        ]

    @torch.no_grad()
    def _snapshot_members(self, best_state: dict[str, Tensor], improved: Tensor) -> None:
        current = self.model.state_dict()
        for k in self._member_tensors(current):
            best_state[k][improved] = current[k][improved]
        for k, v in current.items():
            if k not in self._member_tensors(current) and k != "elite_indices":
                best_state[k] = v.clone()

    @torch.no_grad()
    def _restore_members(self, best_state: dict[str, Tensor]) -> None:
        # Shared tensors (log-variance bounds) come back as of the last improvement.
        current = self.model.state_dict()
        for k, v in current.items():
            if k != "elite_indices":
                v.copy_(best_state[k])
