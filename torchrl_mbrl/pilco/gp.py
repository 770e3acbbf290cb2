"""PILCO's probabilistic dynamics model: independent SE-kernel GPs on state increments.

:class:`GPDynamics` fits one GP per output dimension (the caller passes state-action inputs and
state increments), with ARD length scales per output, in float64. Hyperparameters maximise the
log marginal likelihood (batched independent exact GPs in gpytorch) minus PILCO's curbs on
extreme length scales and signal-to-noise ratios. Above ``max_inducing`` training points the
model switches to a FITC sparse GP (pseudo-inputs optimised with the FITC marginal likelihood),
so the learning loop keeps going past ~1k points.

:meth:`GPDynamics.moment_match` gives the exact predictive moments under a Gaussian input
(:func:`torchrl_mbrl.pilco.moments.se_moment_match`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import gpytorch
import torch
from torch import Tensor, nn

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.pilco.moments import se_kernel, se_moment_match

__all__ = ["GPDynamics", "GPFitReport", "GPNumericalError"]


class GPNumericalError(RuntimeError):
    """The GP kernel matrix could not be factorised, even with the largest allowed jitter."""


@dataclass
class GPFitReport:
    """What one :meth:`GPDynamics.fit` did.

    ``neg_mll`` is the negative log marginal likelihood per data point and output (exact or FITC,
    without the curb penalty); ``train_rmse`` / ``train_std`` compare the posterior mean on the
    training inputs with the targets' spread (a ratio near 0 is a good fit).
    """

    num_points: int
    sparse: bool
    num_inducing: int | None
    neg_mll: list[float]
    train_rmse: list[float]
    train_std: list[float]
    lengthscales: list[list[float]]
    signal_var: list[float]
    noise_var: list[float]
    jitter: float
    fit_seconds: float
    extra: dict = field(default_factory=dict)


class _IndependentExactGP(gpytorch.models.ExactGP):
    """``E`` independent exact GPs as one gpytorch batch (``batch_shape = [E]``), zero mean."""

    def __init__(self, x: Tensor, y: Tensor, likelihood: gpytorch.likelihoods.Likelihood) -> None:
        super().__init__(x, y, likelihood)
        batch_shape = torch.Size([y.shape[0]])
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch_shape)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.RBFKernel(ard_num_dims=x.shape[-1], batch_shape=batch_shape),
            batch_shape=batch_shape,
        )

    def forward(self, x: Tensor) -> gpytorch.distributions.MultivariateNormal:
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x), self.covar_module(x))


def _curb_penalty(
    log_ls: Tensor,
    log_sf2: Tensor,
    log_sn2: Tensor,
    log_std_x: Tensor,
    max_ls_ratio: float | None,
    max_snr: float | None,
    power: int,
) -> Tensor:
    """PILCO's curb: ~0 inside the allowed box, explodes (even power) once outside it.

    Length scales are curbed relative to the inputs' spread (``std_x / r <= l <= std_x * r``),
    the signal-to-noise ratio ``sf / sn`` to ``max_snr``.
    """
    pen = log_ls.new_zeros(())
    if max_ls_ratio is not None:
        pen = pen + (((log_ls - log_std_x) / math.log(max_ls_ratio)) ** power).sum()
    if max_snr is not None:
        pen = pen + ((0.5 * (log_sf2 - log_sn2) / math.log(max_snr)) ** power).sum()
    return pen


class GPDynamics(nn.Module):
    """Independent SE-kernel GPs per output (PILCO's dynamics model), full or FITC-sparse.

    The caller passes ``X`` = state-action inputs `[n, D]` and ``Y`` = state increments `[n, E]`;
    the model itself knows nothing about states. Every output ``a`` has its own ARD length
    scales ``l_a`` `[D]`, signal variance ``sf2_a`` and noise variance ``sn2_a``; the prior mean
    is zero (PILCO's choice for increments).

    Fitting maximises the log marginal likelihood minus PILCO's curbs (length scales within a
    factor ``max_ls_ratio`` of each input's standard deviation, signal-to-noise ratio
    ``sf / sn`` at most ``max_snr``) with L-BFGS, using gpytorch batched exact GPs. The noise
    variance never goes below ``noise_floor``. The final kernel matrix is factorised with
    escalating jitter (up to ``max_jitter * sf2``); if that still fails,
    :class:`GPNumericalError` says to raise ``noise_floor`` or drop duplicate inputs.

    With more than ``max_inducing`` points the model becomes a FITC sparse GP with
    ``max_inducing`` pseudo-inputs per output: hyperparameters are first fitted exactly on a
    random subset of that size, then pseudo-inputs (initialised on a random subset of the data)
    and hyperparameters are optimised jointly with the FITC marginal likelihood on all points.

    Note:
        :meth:`predict` and :meth:`moment_match` describe the *latent* function (model
        uncertainty only, no observation noise) unless ``include_noise=True``. Moment matching
        projects onto a Gaussian: exact first and second moments, not an exact distribution.

    Args:
        max_inducing (int, optional): above this many training points use a FITC sparse GP
            with this many pseudo-inputs (default 300). ``None``: always a full GP.
        noise_floor (float): lower bound of every noise variance (default 1e-6).
        max_ls_ratio (float, optional): length-scale curb factor (default 100). ``None``: no curb.
        max_snr (float, optional): signal-to-noise curb (default 500). ``None``: no curb.
        curb_power (int): the curb's even power (default 30, as in PILCO).
        max_jitter (float): largest jitter tried, relative to ``sf2`` (default 1e-6).
        fit_iters (int): L-BFGS iterations for the exact fit (default 100).
        sparse_fit_iters (int): L-BFGS iterations for the FITC fit (default 60).
        device (torch.device | str, optional): where every tensor lives (default CPU).
        seed (int, optional): seeds the subset and pseudo-input draws.

    Attributes (after :meth:`fit`):
        lengthscales (Tensor): `[E, D]` ARD length scales (not squared).
        signal_var (Tensor): `[E]` signal variances ``sf^2``.
        noise_var (Tensor): `[E]` noise variances ``sn^2``.
        inputs (Tensor): `[n, D]` training inputs (full GP) or `[E, M, D]` pseudo-inputs (FITC).
        beta (Tensor): `[E, n]` (or `[E, M]`) weights of the posterior mean
            ``mean_a(x) = k_a(x, inputs)^T beta[a]``.
        iK (Tensor): `[E, n, n]` (or `[E, M, M]`) so that the latent variance is
            ``sf^2_a - k_a(x)^T iK[a] k_a(x)``: ``(K + sn^2 I)^-1`` for a full GP,
            ``Kuu^-1 - (Kuu + Kuf Lam^-1 Kfu)^-1`` for FITC.
        inducing (Tensor | None): `[E, M, D]` FITC pseudo-inputs, ``None`` for a full GP.
        jitter (float): jitter (relative to ``sf^2``) the final factorisation needed.
        last_report (GPFitReport): what the last fit did.

        ``se_moment_match(gp.inputs, gp.beta, gp.lengthscales, gp.signal_var, m, S, gp.iK)``
        is exactly :meth:`moment_match`.

    Examples:
        >>> X = torch.randn(50, 3, dtype=torch.float64)
        >>> Y = torch.stack([torch.sin(X[:, 0]), X[:, 1] * X[:, 2]], -1)
        >>> gp = GPDynamics(fit_iters=20, seed=0).fit(X, Y)
        >>> mean, var = gp.predict(X[:4])
        >>> mean.shape, var.shape
        (torch.Size([4, 2]), torch.Size([4, 2]))
        >>> M, S, C = gp.moment_match(torch.zeros(3), 0.1 * torch.eye(3))
        >>> M.shape, S.shape, C.shape
        (torch.Size([2]), torch.Size([2, 2]), torch.Size([3, 2]))
    """

    dtype = torch.float64

    def __init__(
        self,
        *,
        max_inducing: int | None = 300,
        noise_floor: float = 1e-6,
        max_ls_ratio: float | None = 100.0,
        max_snr: float | None = 500.0,
        curb_power: int = 30,
        max_jitter: float = 1e-6,
        fit_iters: int = 100,
        sparse_fit_iters: int = 60,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        if max_inducing is not None and max_inducing < 1:
            raise ValueError(f"max_inducing must be >= 1 or None, got {max_inducing}")
        if noise_floor < 0:
            raise ValueError(f"noise_floor must be >= 0, got {noise_floor}")
        if curb_power % 2:
            raise ValueError(f"curb_power must be even (a two-sided curb), got {curb_power}")
        self.max_inducing = max_inducing
        self.noise_floor = float(noise_floor)
        self.max_ls_ratio = max_ls_ratio
        self.max_snr = max_snr
        self.curb_power = curb_power
        self.max_jitter = float(max_jitter)
        self.fit_iters = fit_iters
        self.sparse_fit_iters = sparse_fit_iters
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.seed = seed
        self._generator = torch.Generator(device="cpu")
        if seed is not None:
            self._generator.manual_seed(seed)
        self.last_report: GPFitReport | None = None
        self._fitted = False

    # ------------------------------------------------------------------ public properties
    @property
    def is_fitted(self) -> bool:
        return self._fitted

    @property
    def generator(self) -> torch.Generator:
        """The CPU generator of the sparse fit's subset draws (a trainer checkpoints its
        state to resume the run bitwise)."""
        return self._generator

    @property
    def input_dim(self) -> int:
        self._check_fitted()
        return self.train_x.shape[-1]

    @property
    def output_dim(self) -> int:
        self._check_fitted()
        return self.train_y.shape[-1]

    @property
    def num_train(self) -> int:
        self._check_fitted()
        return self.train_x.shape[0]

    def _check_fitted(self) -> None:
        if not self._fitted:
            raise RuntimeError("GPDynamics is not fitted yet: call .fit(X, Y) first")

    # ------------------------------------------------------------------ fitting
    def _as_tensor(self, x: Tensor, name: str) -> Tensor:
        # Row-major whatever the caller's layout: BLAS kernels may round differently for a
        # transposed operand (measured on an AVX2 AMD EPYC: a fit on column-major data parted
        # from the same fit on row-major data), and a resumed run's data come back row-major.
        x = torch.as_tensor(x).to(device=self.device, dtype=self.dtype).contiguous()
        if not torch.isfinite(x).all():
            raise ValueError(f"{name} contains NaN or inf; drop those transitions before fitting")
        return x

    def fit(self, X: Tensor, Y: Tensor) -> GPDynamics:
        """Fit hyperparameters (and pseudo-inputs when sparse) and cache the posterior.

        Args:
            X (Tensor): `[n, D]` inputs (state-action).
            Y (Tensor): `[n, E]` targets (state increments); `[n]` is read as `E = 1`.

        Returns:
            GPDynamics: ``self``, with ``self.last_report`` (a :class:`GPFitReport`).
        """
        start = time.perf_counter()
        X = self._as_tensor(X, "X")
        Y = self._as_tensor(Y, "Y")
        if Y.dim() == 1:
            Y = Y[:, None]
        if X.dim() != 2 or Y.dim() != 2 or X.shape[0] != Y.shape[0]:
            raise ValueError(
                f"expected X [n, D] and Y [n, E] with the same n, got {tuple(X.shape)} and "
                f"{tuple(Y.shape)}"
            )
        n = X.shape[0]
        if n < 2:
            raise ValueError(f"need at least 2 training points, got {n}")
        std_x = X.std(0)
        # A constant input dimension carries no scale; curb its length scale around 1.
        std_x = torch.where(std_x > 0, std_x, torch.ones_like(std_x))
        self._log_std_x = std_x.log()
        sparse = self.max_inducing is not None and n > self.max_inducing

        if sparse:
            sub = torch.randperm(n, generator=self._generator)[: self.max_inducing].to(self.device)
            log_ls, log_sf2, log_sn2 = self._fit_exact(X[sub], Y[sub])
            ind = torch.randperm(n, generator=self._generator)[: self.max_inducing]
            Z0 = X[ind.to(self.device)].expand(Y.shape[1], -1, -1).clone()
            log_ls, log_sf2, log_sn2, Z = self._fit_fitc(X, Y, Z0, log_ls, log_sf2, log_sn2)
        else:
            log_ls, log_sf2, log_sn2 = self._fit_exact(X, Y)
            Z = None

        self.train_x, self.train_y = X, Y
        self.lengthscales = log_ls.exp()
        self.signal_var = log_sf2.exp()
        self.noise_var = log_sn2.exp()
        self.inducing = Z
        neg_mll = self._condition()
        self._fitted = True

        mean, _ = self.predict(X)
        rmse = (mean - Y).pow(2).mean(0).sqrt()
        self.last_report = GPFitReport(
            num_points=n,
            sparse=sparse,
            num_inducing=None if Z is None else Z.shape[1],
            neg_mll=neg_mll.tolist(),
            train_rmse=rmse.tolist(),
            train_std=Y.std(0).tolist(),
            lengthscales=self.lengthscales.tolist(),
            signal_var=self.signal_var.tolist(),
            noise_var=self.noise_var.tolist(),
            jitter=self.jitter,
            fit_seconds=time.perf_counter() - start,
        )
        return self

    def _init_hypers(self, X: Tensor, Y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        E, D = Y.shape[1], X.shape[1]
        var_y = Y.var(0).clamp_min(1e-10)
        log_ls = self._log_std_x.expand(E, D).clone()
        log_sf2 = var_y.log()
        log_sn2 = (var_y / 100.0).clamp_min(self.noise_floor * 1.01 + 1e-12).log()
        return log_ls, log_sf2, log_sn2

    def _fit_exact(self, X: Tensor, Y: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Batched exact-GP evidence maximisation in gpytorch; returns log hyperparameters."""
        E = Y.shape[1]
        log_ls0, log_sf20, log_sn20 = self._init_hypers(X, Y)
        likelihood = gpytorch.likelihoods.GaussianLikelihood(
            batch_shape=torch.Size([E]),
            noise_constraint=gpytorch.constraints.GreaterThan(self.noise_floor),
        )
        model = _IndependentExactGP(X.expand(E, -1, -1), Y.T.contiguous(), likelihood)
        model = model.to(device=self.device, dtype=self.dtype)
        model.covar_module.base_kernel.lengthscale = log_ls0.exp()[:, None, :]
        model.covar_module.outputscale = log_sf20.exp()
        likelihood.noise = log_sn20.exp()[:, None]
        model.train()
        likelihood.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        opt = torch.optim.LBFGS(
            model.parameters(), lr=1.0, max_iter=self.fit_iters, line_search_fn="strong_wolfe"
        )
        n = X.shape[0]

        def closure() -> Tensor:
            opt.zero_grad()
            out = model(*model.train_inputs)
            loss = -mll(out, model.train_targets).sum()
            loss = loss + self._penalty(*self._gpytorch_log_hypers(model)) / n
            loss.backward()
            return loss

        # Exact Cholesky (no CG / Lanczos) so the fit matches the cached posterior.
        with (
            gpytorch.settings.max_cholesky_size(10**7),
            gpytorch.settings.fast_computations(False, False, False),
        ):
            try:
                opt.step(closure)
            except gpytorch.utils.errors.NotPSDError as err:
                raise GPNumericalError(
                    "the kernel matrix became numerically singular during the hyperparameter "
                    f"fit ({err}); raise noise_floor (now {self.noise_floor:g}) or remove "
                    "duplicate / near-duplicate inputs"
                ) from err
        with torch.no_grad():
            return tuple(h.detach().clone() for h in self._gpytorch_log_hypers(model))

    @staticmethod
    def _gpytorch_log_hypers(model: _IndependentExactGP) -> tuple[Tensor, Tensor, Tensor]:
        log_ls = model.covar_module.base_kernel.lengthscale.squeeze(-2).log()  # [E, D]
        log_sf2 = model.covar_module.outputscale.log()  # [E]
        log_sn2 = model.likelihood.noise.squeeze(-1).log()  # [E]
        return log_ls, log_sf2, log_sn2

    def _penalty(self, log_ls: Tensor, log_sf2: Tensor, log_sn2: Tensor) -> Tensor:
        return _curb_penalty(
            log_ls,
            log_sf2,
            log_sn2,
            self._log_std_x,
            self.max_ls_ratio,
            self.max_snr,
            self.curb_power,
        )

    def _fitc_neg_mll(
        self, X: Tensor, Y: Tensor, Z: Tensor, ls: Tensor, sf2: Tensor, sn2: Tensor
    ) -> tuple[Tensor, dict[str, Tensor]]:
        """FITC negative log marginal likelihood per output `[E]` and the posterior pieces.

        ``Kuu + Kuf Lam^-1 Kfu = Lu A Lu^T`` with ``V = Lu^-1 Kuf``, ``A = I + V Lam^-1 V^T``:
        everything costs ``O(n M^2)`` per output.
        """
        M = Z.shape[1]
        n = X.shape[0]
        eye = torch.eye(M, dtype=self.dtype, device=self.device)
        Kuu = se_kernel(Z, Z, ls, sf2)
        Lu, jitter = _robust_cholesky(Kuu, sf2, self.max_jitter, what="Kuu (pseudo-inputs)")
        Kuf = se_kernel(Z, X, ls, sf2)  # [E, M, n]
        V = torch.linalg.solve_triangular(Lu, Kuf, upper=False)
        # FITC's diagonal correction diag(Kff - Qff) >= 0 up to roundoff.
        lam = (sf2[:, None] - (V * V).sum(1)).clamp_min(0.0) + sn2[:, None]  # [E, n]
        y = Y.T  # [E, n]
        A = eye + (V / lam[:, None, :]) @ V.transpose(-1, -2)
        La = torch.linalg.cholesky(A)
        r = V @ (y / lam)[:, :, None]  # [E, M, 1]
        w = torch.linalg.solve_triangular(La, r, upper=False)
        quad = (y * y / lam).sum(-1) - (w * w).sum((-1, -2))
        logdet = lam.log().sum(-1) + 2.0 * torch.diagonal(La, dim1=-2, dim2=-1).log().sum(-1)
        nll = 0.5 * (quad + logdet + n * math.log(2 * math.pi))
        return nll, {"Lu": Lu, "La": La, "w": w, "jitter": torch.tensor(jitter)}

    def _fit_fitc(
        self,
        X: Tensor,
        Y: Tensor,
        Z0: Tensor,
        log_ls: Tensor,
        log_sf2: Tensor,
        log_sn2: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Joint FITC optimisation of pseudo-inputs and hyperparameters (L-BFGS)."""
        n = X.shape[0]
        floor = self.noise_floor
        p_ls = log_ls.clone().requires_grad_(True)
        p_sf2 = log_sf2.clone().requires_grad_(True)
        # Noise above the floor in log space: sn2 = floor + exp(p).
        p_sn2 = (log_sn2.exp() - floor).clamp_min(1e-12).log().requires_grad_(True)
        p_Z = Z0.clone().requires_grad_(True)
        params = [p_ls, p_sf2, p_sn2, p_Z]
        opt = torch.optim.LBFGS(
            params, lr=1.0, max_iter=self.sparse_fit_iters, line_search_fn="strong_wolfe"
        )

        def closure() -> Tensor:
            opt.zero_grad()
            sn2 = floor + p_sn2.exp()
            nll, _ = self._fitc_neg_mll(X, Y, p_Z, p_ls.exp(), p_sf2.exp(), sn2)
            loss = nll.sum() / n + self._penalty(p_ls, p_sf2, sn2.log()) / n
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            sn2 = floor + p_sn2.exp()
            return p_ls.detach(), p_sf2.detach(), sn2.log(), p_Z.detach()

    # ------------------------------------------------------------------ posterior cache
    def set_hyperparameters(
        self,
        X: Tensor,
        Y: Tensor,
        lengthscales: Tensor,
        signal_var: Tensor,
        noise_var: Tensor,
        inducing: Tensor | None = None,
    ) -> GPDynamics:
        """Condition on data with given hyperparameters (no optimisation).

        Used to load a saved model and to compare against other implementations with the same
        hyperparameters. ``noise_var`` is used as given (the noise floor applies to fitting).

        Args:
            X (Tensor): `[n, D]` inputs.
            Y (Tensor): `[n, E]` targets.
            lengthscales (Tensor): `[E, D]`.
            signal_var (Tensor): `[E]`.
            noise_var (Tensor): `[E]`.
            inducing (Tensor, optional): `[E, M, D]` FITC pseudo-inputs; ``None`` for a full GP.

        Returns:
            GPDynamics: ``self``.
        """
        X = self._as_tensor(X, "X")
        Y = self._as_tensor(Y, "Y")
        if Y.dim() == 1:
            Y = Y[:, None]
        self.train_x, self.train_y = X, Y
        self.lengthscales = self._as_tensor(lengthscales, "lengthscales")
        self.signal_var = self._as_tensor(signal_var, "signal_var")
        self.noise_var = self._as_tensor(noise_var, "noise_var")
        self.inducing = None if inducing is None else self._as_tensor(inducing, "inducing")
        std_x = X.std(0)
        self._log_std_x = torch.where(std_x > 0, std_x, torch.ones_like(std_x)).log()
        self._condition()
        self._fitted = True
        return self

    def _condition(self) -> Tensor:
        """Cache ``inputs``, ``beta`` and ``iK``; returns the negative log ML per point `[E]`."""
        X, Y = self.train_x, self.train_y
        ls, sf2, sn2 = self.lengthscales, self.signal_var, self.noise_var
        n = X.shape[0]
        with torch.no_grad():
            if self.inducing is None:
                K = se_kernel(X, X, ls, sf2)
                K = K + sn2[:, None, None] * torch.eye(n, dtype=self.dtype, device=self.device)
                L, self.jitter = _robust_cholesky(K, sf2, self.max_jitter, what="K + noise I")
                beta = torch.cholesky_solve(Y.T[:, :, None], L).squeeze(-1)  # [E, n]
                self.iK = torch.cholesky_inverse(L)
                self.beta = beta
                self.inputs = X
                logdet = 2.0 * torch.diagonal(L, dim1=-2, dim2=-1).log().sum(-1)
                nll = 0.5 * ((Y.T * beta).sum(-1) + logdet + n * math.log(2 * math.pi))
            else:
                Z = self.inducing
                nll, parts = self._fitc_neg_mll(X, Y, Z, ls, sf2, sn2)
                Lu, La, w = parts["Lu"], parts["La"], parts["w"]
                self.jitter = float(parts["jitter"])
                M = Z.shape[1]
                eye = torch.eye(M, dtype=self.dtype, device=self.device)
                # beta = Lu^-T A^-1 r, iK = Kuu^-1 - (Kuu + Kuf Lam^-1 Kfu)^-1
                #      = Lu^-T (I - A^-1) Lu^-1.
                a_inv_r = torch.linalg.solve_triangular(La.transpose(-1, -2), w, upper=True)
                self.beta = torch.linalg.solve_triangular(
                    Lu.transpose(-1, -2), a_inv_r, upper=True
                ).squeeze(-1)
                Linv = torch.linalg.solve_triangular(Lu, eye.expand_as(Lu), upper=False)
                middle = eye - torch.cholesky_inverse(La)
                self.iK = Linv.transpose(-1, -2) @ middle @ Linv
                self.iK = 0.5 * (self.iK + self.iK.transpose(-1, -2))
                self.inputs = Z
        return nll / n

    # ------------------------------------------------------------------ prediction
    def predict(self, X: Tensor, include_noise: bool = False) -> tuple[Tensor, Tensor]:
        """Posterior mean and latent variance at test inputs.

        Args:
            X (Tensor): `[m, D]` test inputs.
            include_noise (bool): add the noise variance (predict a noisy observation).

        Returns:
            tuple[Tensor, Tensor]: ``mean`` `[m, E]` and ``var`` `[m, E]`.
        """
        self._check_fitted()
        X = torch.as_tensor(X).to(device=self.device, dtype=self.dtype)
        if X.dim() != 2 or X.shape[1] != self.input_dim:
            raise ValueError(f"X must be [m, {self.input_dim}], got {tuple(X.shape)}")
        k = se_kernel(X, self.inputs, self.lengthscales, self.signal_var)  # [E, m, n]
        mean = (k @ self.beta[:, :, None]).squeeze(-1)
        # Latent variance is >= 0 exactly; clamp the roundoff only.
        var = (self.signal_var[:, None] - ((k @ self.iK) * k).sum(-1)).clamp_min(0.0)
        if include_noise:
            var = var + self.noise_var[:, None]
        if not torch.isfinite(mean + var).all():
            self._raise_nonfinite("predict", X)
        return mean.T, var.T

    def moment_match(
        self, mean: Tensor, cov: Tensor, include_noise: bool = False
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Exact predictive moments of the GP outputs for a Gaussian input ``x ~ N(mean, cov)``.

        Differentiable by autograd with respect to ``mean`` and ``cov``. Inputs are cast to
        float64 on the model's device.

        Args:
            mean (Tensor): `[D]` input mean.
            cov (Tensor): `[D, D]` input covariance (may be singular).
            include_noise (bool): add the noise variances to the diagonal of ``S``.

        Returns:
            M (Tensor): `[E]` ``E[f(x)]``.
            S (Tensor): `[E, E]` ``Cov[f(x)]`` with cross-output terms and the expected latent
                (model-uncertainty) variance on the diagonal.
            C (Tensor): `[D, E]` ``Cov[x, f(x)]`` (not premultiplied by ``cov^-1``).
        """
        self._check_fitted()
        mean = mean.to(device=self.device, dtype=self.dtype)
        cov = cov.to(device=self.device, dtype=self.dtype)
        M, S, C = se_moment_match(
            self.inputs, self.beta, self.lengthscales, self.signal_var, mean, cov, self.iK
        )
        if include_noise:
            S = S + torch.diag(self.noise_var)
        with torch.no_grad():
            finite = torch.isfinite(M.sum() + S.sum() + C.sum())
        if not finite:
            self._raise_nonfinite("moment_match", mean, cov)
        return M, S, C

    def _raise_nonfinite(self, where: str, *inputs: Tensor) -> None:
        # Only on the failure path: name what made the output non-finite.
        names = ("lengthscales", "signal_var", "noise_var", "inputs", "beta", "iK")
        bad = [n for n in names if not torch.isfinite(getattr(self, n)).all()]
        if bad:
            cause = (f"the GP's {', '.join(bad)} hold NaN/inf; refit it or load a good "
                     "checkpoint")
        elif not all(torch.isfinite(t).all() for t in inputs):
            cause = "its inputs hold NaN/inf (a diverged state distribution or controller)"
        else:
            cause = ("its parameters and inputs are finite, so the computation overflowed (an "
                     "input covariance far from positive definite, or inputs far from the data)")
        raise NonFiniteError(f"GPDynamics.{where} produced NaN/inf: {cause}.")

    # ------------------------------------------------------------------ save / load
    def get_state(self) -> dict[str, Tensor | None]:
        """Data, hyperparameters and pseudo-inputs: everything :meth:`load_state` needs."""
        self._check_fitted()
        return {
            "train_x": self.train_x,
            "train_y": self.train_y,
            "lengthscales": self.lengthscales,
            "signal_var": self.signal_var,
            "noise_var": self.noise_var,
            "inducing": self.inducing,
        }

    def load_state(self, state: dict[str, Tensor | None]) -> GPDynamics:
        """Restore from :meth:`get_state` (recomputes the cached posterior)."""
        return self.set_hyperparameters(
            state["train_x"],
            state["train_y"],
            state["lengthscales"],
            state["signal_var"],
            state["noise_var"],
            state.get("inducing"),
        )


def _robust_cholesky(
    K: Tensor, scale: Tensor, max_jitter: float, what: str = "kernel matrix"
) -> tuple[Tensor, float]:
    """Cholesky of a batch `[E, n, n]`, adding jitter ``j * scale`` with ``j`` escalating
    from 0 over 1e-12, 1e-11, ... up to ``max_jitter``. Returns the factor and the jitter used.
    """
    eye = torch.eye(K.shape[-1], dtype=K.dtype, device=K.device)
    levels = [0.0]
    j = 1e-12
    while j <= max_jitter * (1 + 1e-9):
        levels.append(j)
        j *= 10.0
    for j in levels:
        L, info = torch.linalg.cholesky_ex(K + j * scale[:, None, None] * eye)
        if not bool((info != 0).any()):
            return L, j
    bad = torch.nonzero(info != 0).flatten().tolist()
    raise GPNumericalError(
        f"Cholesky of {what} failed for output(s) {bad} even with jitter {levels[-1]:g} x "
        "signal variance. The data are too ill-conditioned for the noise level: raise "
        "noise_floor (or the noise variance), allow a larger max_jitter, or remove duplicate / "
        "near-duplicate inputs."
    )
