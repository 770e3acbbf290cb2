"""A learned termination classifier, for envs whose termination function is not known.

EXTENSION, not original MBPO: the paper's code uses hand-written termination functions per
task. This model is the fallback when neither an explicit function nor a registered
:class:`~torchrl_mbrl.envs.Task` is available.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor, nn

__all__ = ["TerminationModel", "TerminationReport"]


@dataclass
class TerminationReport:
    """Holdout scores of one :meth:`TerminationModel.fit` (positives = terminal transitions).

    ``precision``/``recall`` are NaN when the holdout has no predicted/actual positives.
    """

    num_rows: int
    num_terminal: int
    holdout_rows: int
    holdout_accuracy: float
    holdout_precision: float
    holdout_recall: float
    steps: int


class TerminationModel(nn.Module):
    """Binary classifier ``p(terminated | next_obs)`` trained on real ``terminated`` flags.

    Time-limit truncations must not be passed as terminations (MBPO passes
    ``dones * (1 - timeouts)``). The classifier is an MLP on the standardised next
    observation (the state an env checks after a step). Terminal transitions are rare, so
    every minibatch is balanced (half terminal rows, half not); the decision ``p >= threshold``
    therefore favours recall over precision. Until a terminal transition has been seen the
    model predicts "never terminates" without training. Consecutive fits warm-start.

    Args:
        obs_dim (int): observation size ``o``.

    Keyword Args:
        hidden_sizes (tuple[int, ...]): hidden widths (default ``(64, 64)``).
        threshold (float): decision threshold on the probability (default 0.5).
        steps (int): Adam steps per :meth:`fit` (default 300).
        batch_size (int): rows per step (default 256).
        lr (float): Adam learning rate (default 1e-3).
        holdout_ratio (float): share of rows held out for the logged scores (default 0.2).
        device: where parameters live (CPU default).
        seed (int, optional): seeds the weights, the split and the minibatches.

    Examples:
        >>> model = TerminationModel(2, hidden_sizes=(16,), steps=60, lr=1e-2, seed=0)
        >>> next_obs = torch.randn(500, 2, generator=torch.Generator().manual_seed(0))
        >>> report = model.fit(next_obs, next_obs[:, 0] > 1.0)  # terminal past x = 1
        >>> report.num_rows, report.holdout_rows, report.steps
        (500, 100, 60)
        >>> model(None, None, torch.tensor([[3.0, 0.0], [-3.0, 0.0]]))
        tensor([ True, False])
    """

    def __init__(
        self,
        obs_dim: int,
        *,
        hidden_sizes: tuple[int, ...] = (64, 64),
        threshold: float = 0.5,
        steps: int = 300,
        batch_size: int = 256,
        lr: float = 1e-3,
        holdout_ratio: float = 0.2,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"threshold must be in (0, 1), got {threshold}.")
        if not 0.0 <= holdout_ratio < 1.0:
            raise ValueError(f"holdout_ratio must be in [0, 1), got {holdout_ratio}.")
        if steps < 1 or batch_size < 2:
            raise ValueError("steps must be >= 1 and batch_size >= 2.")
        self.obs_dim = int(obs_dim)
        self.threshold = float(threshold)
        self.steps = int(steps)
        self.batch_size = int(batch_size)
        self.holdout_ratio = float(holdout_ratio)
        dev = torch.device(device) if device is not None else torch.device("cpu")
        seed = int(torch.randint(2**31, ()).item()) if seed is None else int(seed)
        self.generator = torch.Generator()
        self.generator.manual_seed(seed)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            layers: list[nn.Module] = []
            width = self.obs_dim
            for h in hidden_sizes:
                layers += [nn.Linear(width, h), nn.SiLU()]
                width = h
            layers.append(nn.Linear(width, 1))
            self.net = nn.Sequential(*layers).to(dev)
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.register_buffer("input_mean", torch.zeros(self.obs_dim, device=dev))
        self.register_buffer("input_std", torch.ones(self.obs_dim, device=dev))
        # 0 until a terminal transition has been seen: then the model always says "no"
        self.register_buffer("trained", torch.zeros((), dtype=torch.float32, device=dev))
        self.last_report: TerminationReport | None = None

    @property
    def device(self) -> torch.device:
        return self.input_mean.device

    def logits(self, next_obs: Tensor) -> Tensor:
        """Logits `[...]` for next observations `[..., o]`."""
        x = (next_obs.to(self.device, torch.float32) - self.input_mean) / self.input_std
        return self.net(x).squeeze(-1)

    @torch.no_grad()
    def forward(self, obs: Any, action: Any, next_obs: Tensor) -> Tensor:
        """Termination flags, bool `[...]`, with the ``termination_fn(obs, action, next_obs)``
        signature (``obs`` and ``action`` are unused)."""
        if float(self.trained) == 0.0:
            return torch.zeros(next_obs.shape[:-1], dtype=torch.bool, device=next_obs.device)
        prob = torch.sigmoid(self.logits(next_obs))
        return (prob >= self.threshold).to(next_obs.device)

    def fit(self, next_obs: Tensor, terminated: Tensor) -> TerminationReport:
        """Train on next observations `[N, o]` and true terminations `[N]` (bool or 0/1).

        Returns:
            TerminationReport with accuracy/precision/recall on the held-out rows (on the
            training rows when the data is too small to split). Also :attr:`last_report`.
        """
        x = torch.as_tensor(next_obs, dtype=torch.float32, device=self.device)
        y = torch.as_tensor(terminated, device=self.device).reshape(-1).to(torch.float32)
        if x.dim() != 2 or x.shape[1] != self.obs_dim or x.shape[0] != y.shape[0]:
            raise ValueError(
                f"fit expects next_obs [N, {self.obs_dim}] and terminated [N], got "
                f"{tuple(x.shape)} and {tuple(y.shape)}."
            )
        if not bool(torch.isfinite(x).all()):
            raise ValueError("next_obs holds NaN or inf; drop or fix those transitions first.")
        n = x.shape[0]
        perm = torch.randperm(n, generator=self.generator).to(self.device)
        num_hold = int(n * self.holdout_ratio)
        if num_hold < 1 or n - num_hold < 2:
            hold, train = perm, perm
        else:
            hold, train = perm[:num_hold], perm[num_hold:]
        pos, neg = train[y[train] > 0.5], train[y[train] <= 0.5]
        steps = 0
        if len(pos) > 0:
            with torch.no_grad():
                std = x.std(0) if n > 1 else torch.ones_like(x[0])
                self.input_mean.copy_(x.mean(0))
                self.input_std.copy_(torch.where(std < 1e-6, torch.ones_like(std), std))
            self.trained.fill_(1.0)
            half = max(1, self.batch_size // 2)
            self.net.train()
            for _ in range(self.steps):
                rows = [pos, neg] if len(neg) > 0 else [pos]
                idx = torch.cat(
                    [
                        r[torch.randint(len(r), (half,), generator=self.generator).to(r.device)]
                        for r in rows
                    ]
                )
                loss = nn.functional.binary_cross_entropy_with_logits(self.logits(x[idx]), y[idx])
                self.optimizer.zero_grad()
                loss.backward()
                self.optimizer.step()
                steps += 1
        pred = self(None, None, x[hold]).to(torch.float32)
        truth = y[hold]
        tp = float((pred * truth).sum())
        report = TerminationReport(
            num_rows=n,
            num_terminal=int(y.sum()),
            holdout_rows=int(hold.shape[0]),
            holdout_accuracy=float((pred == truth).float().mean()),
            holdout_precision=tp / float(pred.sum()) if float(pred.sum()) > 0 else float("nan"),
            holdout_recall=tp / float(truth.sum()) if float(truth.sum()) > 0 else float("nan"),
            steps=steps,
        )
        self.last_report = report
        return report
