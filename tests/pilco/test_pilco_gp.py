"""PILCO GP dynamics: fit, sparse switch, exact moment matching vs Monte Carlo, gradients."""

from __future__ import annotations

import pytest
import torch

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.pilco.gp import GPDynamics, GPNumericalError
from torchrl_mbrl.pilco.moments import se_kernel, se_moment_match

DT = torch.float64
NUM_MC = 100_000


def _data(n: int, seed: int, noise: float = 0.05) -> tuple[torch.Tensor, torch.Tensor]:
    """A 3-input, 3-output smooth function with correlated outputs (shared input x0)."""
    g = torch.Generator().manual_seed(seed)
    X = torch.randn(n, 3, generator=g, dtype=DT) * torch.tensor([1.0, 0.8, 1.2], dtype=DT)
    Y = torch.stack(
        [
            torch.sin(1.5 * X[:, 0]) + 0.3 * X[:, 1],
            torch.cos(X[:, 0]) * X[:, 2] * 0.5,
            0.4 * X[:, 1] * X[:, 0] + torch.sin(X[:, 2]),
        ],
        -1,
    )
    return X, Y + noise * torch.randn(n, 3, generator=g, dtype=DT)


def _input_gaussian(device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    mean = torch.tensor([0.3, -0.2, 0.4], dtype=DT, device=device)
    A = torch.tensor([[0.5, 0.0, 0.0], [0.2, 0.4, 0.0], [-0.1, 0.25, 0.45]], dtype=DT)
    return mean, (A @ A.T).to(device)


def _monte_carlo(
    gp: GPDynamics, mean: torch.Tensor, cov: torch.Tensor, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """x ~ N(mean, cov), then f(x) ~ GP posterior: mean(x) + sqrt(latent var(x)) * eps."""
    g = torch.Generator().manual_seed(seed)
    L = torch.linalg.cholesky(cov.cpu() + 1e-12 * torch.eye(cov.shape[0], dtype=DT))
    xs, fs = [], []
    for _ in range(NUM_MC // 50_000):
        x = mean.cpu() + torch.randn(50_000, cov.shape[0], generator=g, dtype=DT) @ L.T
        m, v = gp.predict(x.to(gp.device))
        eps = torch.randn(m.shape, generator=g, dtype=DT).to(gp.device)
        xs.append(x.to(gp.device))
        fs.append(m + v.sqrt() * eps)
    x, f = torch.cat(xs), torch.cat(fs)
    fc, xc = f - f.mean(0), x - x.mean(0)
    return f.mean(0), fc.T @ fc / f.shape[0], xc.T @ fc / f.shape[0]


def _assert_moments_close(
    mm: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    mc: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    cov_x: torch.Tensor,
) -> None:
    """Mean within 1 %, covariances within 3 %, each relative to the scale of the entry
    (std of the output for means; sqrt(var_a var_b) for covariances) so that entries near zero
    are judged by the spread they live in, not by their own tiny magnitude."""
    M, S, C = mm
    M_mc, S_mc, C_mc = mc
    sd = S_mc.diagonal().sqrt()
    sdx = cov_x.diagonal().sqrt()
    assert ((M - M_mc).abs() <= 0.01 * (M_mc.abs() + sd)).all(), (M, M_mc)
    assert ((S - S_mc).abs() <= 0.03 * sd[:, None] * sd[None, :]).all(), (S, S_mc)
    assert ((C - C_mc).abs() <= 0.03 * sdx[:, None] * sd[None, :]).all(), (C, C_mc)
    # The test is only meaningful if the outputs really are correlated and uncertain.
    corr = S_mc / (sd[:, None] * sd[None, :])
    assert corr.triu(1).abs().max() > 0.1


class TestGPFit:
    def test_recovers_length_scales(self, device: torch.device) -> None:
        g = torch.Generator().manual_seed(0)
        X = torch.randn(120, 2, generator=g, dtype=DT) * 2.0
        # Varies along dim 0 with length scale ~1, flat along dim 1.
        Y = torch.sin(X[:, :1]) + 0.02 * torch.randn(120, 1, generator=g, dtype=DT)
        gp = GPDynamics(device=device, seed=0).fit(X, Y)
        ls = gp.lengthscales[0]
        assert 0.5 < ls[0] < 2.5, ls
        assert ls[1] > 20 * ls[0], ls
        assert gp.noise_var[0] == pytest.approx(0.02**2, rel=0.5)
        assert gp.last_report is not None and not gp.last_report.sparse
        assert gp.last_report.train_rmse[0] < 0.05
        mean, var = gp.predict(X[:5].to(device))
        assert mean.shape == (5, 1) and var.shape == (5, 1) and mean.device.type == device.type
        assert torch.allclose(mean.cpu(), Y[:5], atol=0.06)

    def test_infers_dims_and_checks_input(self) -> None:
        X, Y = _data(30, seed=1)
        gp = GPDynamics(seed=0, fit_iters=20).fit(X, Y[:, 0])
        assert (gp.input_dim, gp.output_dim, gp.num_train) == (3, 1, 30)
        with pytest.raises(ValueError, match="same n"):
            GPDynamics().fit(X, Y[:10])
        X_bad = X.clone()
        X_bad[3, 1] = float("nan")
        with pytest.raises(ValueError, match="NaN"):
            GPDynamics().fit(X_bad, Y)
        with pytest.raises(RuntimeError, match="fit"):
            GPDynamics().predict(X)
        with pytest.raises(ValueError, match=r"\[m, 3\]"):
            gp.predict(X[:, :2])

    def test_ill_conditioned_rescued_by_jitter_or_clear_error(self) -> None:
        g = torch.Generator().manual_seed(2)
        X = torch.randn(20, 2, generator=g, dtype=DT)
        X = torch.cat([X, X, X])  # exact duplicates
        Y = torch.sin(X[:, :1])
        hypers = (torch.ones(1, 2, dtype=DT), torch.ones(1, dtype=DT), torch.zeros(1, dtype=DT))
        # Zero noise + duplicates: K is singular; escalating jitter rescues it.
        gp = GPDynamics().set_hyperparameters(X, Y, *hypers)
        assert gp.jitter > 0
        mean, _ = gp.predict(X[:5])
        assert torch.isfinite(mean).all() and torch.allclose(mean, Y[:5], atol=1e-3)
        # Without jitter allowed: the clear error naming the fix.
        with pytest.raises(GPNumericalError, match=r"noise_floor.*duplicate"):
            GPDynamics(max_jitter=0.0).set_hyperparameters(X, Y, *hypers)
        # A full fit on the same noise-free duplicated data stays well posed: the SNR curb
        # (a steep soft penalty, not a hard bound) keeps the noise from collapsing to 0.
        gp = GPDynamics(noise_floor=0.0, seed=0, fit_iters=50).fit(X, Y)
        assert gp.noise_var[0] > 0 and gp.signal_var[0] / gp.noise_var[0] <= 10 * 500**2
        assert torch.isfinite(gp.beta).all()
        assert torch.allclose(gp.predict(X[:5])[0], Y[:5], atol=1e-2)

    def test_sparse_switch_and_quality(self, device: torch.device) -> None:
        X, Y = _data(400, seed=3)
        sparse = GPDynamics(max_inducing=40, sparse_fit_iters=40, device=device, seed=0).fit(X, Y)
        report = sparse.last_report
        assert report.sparse and report.num_inducing == 40
        assert sparse.inputs.shape == (3, 40, 3)
        X_test, Y_test = _data(200, seed=4, noise=0.0)
        mean, var = sparse.predict(X_test.to(device))
        rmse = (mean.cpu() - Y_test).pow(2).mean(0).sqrt()
        assert (rmse < 0.15 * Y_test.std(0)).all(), rmse
        assert (var >= 0).all()
        # Same seed, same model.
        again = GPDynamics(max_inducing=40, sparse_fit_iters=40, device=device, seed=0).fit(X, Y)
        assert torch.equal(sparse.inducing, again.inducing)

    @pytest.mark.parametrize("max_inducing", [None, 30], ids=["full", "fitc"])
    def test_fit_does_not_depend_on_the_data_layout(self, max_inducing) -> None:
        # a trainer's data may be column-major (a transpose of a stack) in one run and
        # row-major (loaded from a checkpoint) in its resumed twin: same values, same seed,
        # bit-identical GP (on an AVX2 EPYC the column-major fit parted by 1e-3 in its NLL)
        X, Y = _data(80, seed=7)
        column_major = X.t().contiguous().t()
        assert torch.equal(column_major, X) and column_major.stride() != X.stride()
        fits = [GPDynamics(max_inducing=max_inducing, fit_iters=20, sparse_fit_iters=20,
                           seed=0).fit(x, Y) for x in (X, column_major)]
        for name, value in fits[0].get_state().items():
            assert value is None or torch.equal(value, fits[1].get_state()[name]), name
        assert fits[0].last_report.neg_mll == fits[1].last_report.neg_mll

    def test_save_load_round_trip(self) -> None:
        X, Y = _data(40, seed=5)
        gp = GPDynamics(seed=0, fit_iters=30).fit(X, Y)
        state = {k: None if v is None else v.clone() for k, v in gp.get_state().items()}
        loaded = GPDynamics().load_state(state)
        mean, cov = _input_gaussian(torch.device("cpu"))
        for a, b in zip(gp.moment_match(mean, cov), loaded.moment_match(mean, cov)):
            torch.testing.assert_close(a, b)


class TestMomentMatching:
    @pytest.mark.parametrize("sparse", [False, True], ids=["full", "fitc"])
    def test_against_monte_carlo(self, device: torch.device, sparse: bool) -> None:
        # Noisy data and a wide input spread, so that model uncertainty matters (checked below).
        if sparse:
            X, Y = _data(100, seed=6, noise=0.2)
            gp = GPDynamics(
                max_inducing=25, fit_iters=30, sparse_fit_iters=30, device=device, seed=0
            )
        else:
            X, Y = _data(50, seed=6, noise=0.2)
            gp = GPDynamics(fit_iters=30, device=device, seed=0)
        gp.fit(X, Y)
        assert gp.last_report.sparse == sparse
        mean, cov = _input_gaussian(device)
        mean, cov = 2 * mean, 6 * cov
        mm = gp.moment_match(mean, cov)
        mc = _monte_carlo(gp, mean, cov, seed=7)
        _assert_moments_close(mm, mc, cov)
        # Without the expected latent variance the covariance would miss the 3 % tolerance.
        _, S_no_model_var, _ = se_moment_match(
            gp.inputs, gp.beta, gp.lengthscales, gp.signal_var, mean, cov
        )
        model_var_share = (mm[1] - S_no_model_var).diagonal() / mm[1].diagonal()
        assert model_var_share.max() > 0.06, model_var_share

    def test_singular_input_cov_against_monte_carlo(self) -> None:
        """A state-action covariance with the action a linear function of the state is
        singular; moment matching must not invert it."""
        X, Y = _data(60, seed=8)
        gp = GPDynamics(seed=0, fit_iters=30).fit(X, Y)
        J = torch.tensor([[1.0, 0.0], [0.0, 1.0], [0.5, -0.7]], dtype=DT)
        cov2 = torch.tensor([[0.3, 0.1], [0.1, 0.2]], dtype=DT)
        cov = J @ cov2 @ J.T
        assert torch.linalg.matrix_rank(cov) == 2
        mean = torch.tensor([0.1, 0.2, -0.3], dtype=DT)
        _assert_moments_close(gp.moment_match(mean, cov), _monte_carlo(gp, mean, cov, 9), cov)

    def test_point_input_equals_predict(self) -> None:
        X, Y = _data(50, seed=10)
        gp = GPDynamics(seed=0, fit_iters=30).fit(X, Y)
        x = torch.tensor([0.2, 0.1, -0.4], dtype=DT)
        M, S, C = gp.moment_match(x, 1e-12 * torch.eye(3, dtype=DT))
        mean, var = gp.predict(x[None])
        torch.testing.assert_close(M, mean[0])
        torch.testing.assert_close(S.diagonal(), var[0], atol=1e-8, rtol=1e-6)
        assert C.abs().max() < 1e-9
        _, S_noisy, _ = gp.moment_match(x, 1e-12 * torch.eye(3, dtype=DT), include_noise=True)
        torch.testing.assert_close(S_noisy.diagonal() - S.diagonal(), gp.noise_var)

    def test_gradcheck(self, device: torch.device) -> None:
        X, Y = _data(12, seed=11)
        gp = GPDynamics(seed=0, fit_iters=10, device=device).fit(X[:, :2], Y[:, :2])
        A = torch.tensor([[0.3, 0.05], [0.1, 0.25]], dtype=DT, device=device)
        mean = torch.tensor([0.1, -0.2], dtype=DT, device=device, requires_grad=True)
        root = A.clone().requires_grad_(True)

        def f(m: torch.Tensor, r: torch.Tensor) -> tuple[torch.Tensor, ...]:
            return gp.moment_match(m, r @ r.T)  # symmetric PSD cov from an unconstrained root

        assert torch.autograd.gradcheck(f, (mean, root))

    def test_gradcheck_deterministic_controller_form(self) -> None:
        """The RBF-controller form (no iK) is differentiable in its own parameters too."""
        g = torch.Generator().manual_seed(12)
        inputs = torch.randn(6, 2, generator=g, dtype=DT, requires_grad=True)
        beta = torch.randn(2, 6, generator=g, dtype=DT, requires_grad=True)
        ls = (0.5 + torch.rand(2, 2, generator=g, dtype=DT)).requires_grad_(True)
        sf2 = torch.ones(2, dtype=DT)
        mean = torch.tensor([0.2, 0.1], dtype=DT, requires_grad=True)
        cov = torch.tensor([[0.2, 0.05], [0.05, 0.1]], dtype=DT)

        def f(*args: torch.Tensor) -> tuple[torch.Tensor, ...]:
            return se_moment_match(args[0], args[1], args[2], sf2, args[3], cov)

        assert torch.autograd.gradcheck(f, (inputs, beta, ls, mean))

    def test_per_output_inputs_match_shared(self) -> None:
        """`[E, n, D]` inputs (sparse GP pseudo-inputs) equal the shared `[n, D]` form."""
        g = torch.Generator().manual_seed(13)
        X = torch.randn(8, 3, generator=g, dtype=DT)
        beta = torch.randn(4, 8, generator=g, dtype=DT)
        ls = 0.5 + torch.rand(4, 3, generator=g, dtype=DT)
        sf2 = 0.5 + torch.rand(4, generator=g, dtype=DT)
        iK = torch.linalg.inv(se_kernel(X, X, ls, sf2) + 0.1 * torch.eye(8, dtype=DT))
        mean, cov = _input_gaussian(torch.device("cpu"))
        shared = se_moment_match(X, beta, ls, sf2, mean, cov, iK)
        per_output = se_moment_match(X.expand(4, 8, 3), beta, ls, sf2, mean, cov, iK)
        for a, b in zip(shared, per_output):
            torch.testing.assert_close(a, b)
        with pytest.raises(ValueError, match="iK"):
            se_moment_match(X, beta, ls, sf2, mean, cov, iK[:2])


class TestNonFiniteOutputs:
    """Issue 16 item 4: a GP with NaN parameters must not hand NaN moments to PILCO silently."""

    def _gp(self) -> GPDynamics:
        g = torch.Generator().manual_seed(0)
        X = torch.randn(30, 2, generator=g, dtype=torch.float64)
        return GPDynamics(seed=0, fit_iters=5).fit(X, torch.sin(X))

    def test_nonfinite_parameters_refused(self) -> None:
        gp = self._gp()
        gp.beta = gp.beta.clone()
        gp.beta[0, 3] = float("nan")
        with pytest.raises(NonFiniteError, match=r"GPDynamics.predict .*beta"):
            gp.predict(torch.zeros(4, 2, dtype=torch.float64))
        with pytest.raises(NonFiniteError, match=r"GPDynamics.moment_match .*beta"):
            gp.moment_match(torch.zeros(2), 0.1 * torch.eye(2))

    def test_nonfinite_input_named(self) -> None:
        gp = self._gp()
        with pytest.raises(NonFiniteError, match="inputs hold NaN"):
            gp.moment_match(torch.tensor([float("nan"), 0.0]), 0.1 * torch.eye(2))
        M, S, C = gp.moment_match(torch.zeros(2), 0.1 * torch.eye(2))  # finite: passes
        assert torch.isfinite(M).all() and torch.isfinite(S).all() and torch.isfinite(C).all()
