"""GaussianEnsemble and EnsembleTrainer: batching, bounds, priors, and a heteroscedastic toy."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_mbrl.models import EnsembleTrainer, GaussianEnsemble
from torchrl_mbrl.models.metrics import calibration, gaussian_nll, mixture_nll


def _noise_std(x: torch.Tensor) -> torch.Tensor:
    return 0.05 + 0.2 * x.abs()


def _toy(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    # 1-D heteroscedastic regression: the noise grows with |x|.
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n, 1, generator=g) * 6 - 3
    y = torch.sin(x) + _noise_std(x) * torch.randn(n, 1, generator=g)
    return x, y


@pytest.fixture(scope="module")
def toy_fit() -> dict[str, object]:
    x, y = _toy(2000, seed=0)
    model = GaussianEnsemble(1, 1, num_members=5, hidden_sizes=(64, 64), seed=0)
    report = EnsembleTrainer(model, seed=0).fit(x, y)
    homo = GaussianEnsemble(1, 1, num_members=5, hidden_sizes=(64, 64), seed=0, deterministic=True)
    homo_report = EnsembleTrainer(homo, seed=0).fit(x, y)
    return {
        "model": model,
        "report": report,
        "homo": homo,
        "homo_report": homo_report,
        "x": x,
        "y": y,
    }


class TestGaussianEnsemble:
    @pytest.mark.parametrize("batch", [1, 17])
    def test_shapes_shared_and_per_member(self, device: torch.device, batch: int) -> None:
        model = GaussianEnsemble(3, 2, num_members=4, hidden_sizes=(8, 8), device=device, seed=0)
        mean, log_var = model(torch.randn(batch, 3, device=device))
        assert mean.shape == log_var.shape == (4, batch, 2)
        mean, log_var = model(torch.randn(4, batch, 3, device=device))
        assert mean.shape == (4, batch, 2)
        pred = model.predict(torch.randn(batch, 3, device=device), full_cov=True)
        assert pred.mean.shape == pred.aleatoric_var.shape == pred.epistemic_var.shape == (batch, 2)
        assert pred.member_mean.shape == (4, batch, 2)
        assert pred.epistemic_cov.shape == (batch, 2, 2)
        torch.testing.assert_close(
            torch.diagonal(pred.epistemic_cov, dim1=-2, dim2=-1), pred.epistemic_var
        )
        torch.testing.assert_close(pred.total_var, pred.aleatoric_var + pred.epistemic_var)

    def test_batched_equals_loop_over_members(self) -> None:
        model = GaussianEnsemble(3, 2, num_members=3, hidden_sizes=(8,), seed=1)
        x = torch.randn(3, 5, 3)
        mean, _ = model(x)
        for e in range(3):
            h = torch.nn.functional.silu(x[e] @ model.layers[0].weight[e] + model.layers[0].bias[e])
            out = h @ model.layers[1].weight[e] + model.layers[1].bias[e]
            torch.testing.assert_close(mean[e], out[:, :2])
        sub_mean, _ = model(x[[2, 0]], members=torch.tensor([2, 0]))
        torch.testing.assert_close(sub_mean, mean[[2, 0]])

    def test_autocast_inference_uses_cached_low_precision_weights(self) -> None:
        ens = GaussianEnsemble(3, 2, num_members=4, hidden_sizes=(32, 32), seed=0,
                               prior_scale=0.5)
        x = torch.randn(4, 50, 3)
        members = torch.tensor([2, 0])
        with torch.no_grad():
            ref_mean, ref_var = ens(x[:2], members)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                mean, log_var = ens(x[:2], members)
        assert mean.dtype == torch.float32 and log_var.dtype == torch.float32
        torch.testing.assert_close(mean, ref_mean, atol=0.05, rtol=0.05)
        torch.testing.assert_close(log_var, ref_var, atol=0.05, rtol=0.05)
        # An optimiser step changes the weights in place: the bf16 copy must follow.
        opt = torch.optim.SGD(ens.parameters(), lr=1.0)
        opt.zero_grad()
        ens(x)[0].sum().backward()
        opt.step()
        with torch.no_grad():
            new_ref, _ = ens(x[:2], members)
            with torch.autocast("cpu", dtype=torch.bfloat16):
                new_mean, _ = ens(x[:2], members)
        assert (new_ref - ref_mean).abs().max() > 0.5  # the step moved the outputs
        torch.testing.assert_close(new_mean, new_ref, atol=0.05, rtol=0.05)
        # ... and so must load_state_dict.
        other = GaussianEnsemble(3, 2, num_members=4, hidden_sizes=(32, 32), seed=1,
                                 prior_scale=0.5)
        ens.load_state_dict(other.state_dict())
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            loaded, _ = ens(x[:2], members)
            expected, _ = other(x[:2], members)
        torch.testing.assert_close(loaded, expected)
        # With autograd on, autocast's own path runs (gradients reach the fp32 weights).
        with torch.autocast("cpu", dtype=torch.bfloat16):
            ens(x)[0].float().sum().backward()
        assert ens.layers[0].weight.grad is not None

    def test_wrong_shapes_raise(self) -> None:
        model = GaussianEnsemble(3, 2, num_members=4, hidden_sizes=(8,), seed=0)
        with pytest.raises(ValueError, match="in_features=3"):
            model(torch.randn(5, 4))
        with pytest.raises(ValueError, match=r"\[E=4, B, 3\]"):
            model(torch.randn(3, 5, 3))
        with pytest.raises(ValueError, match="one value per linear layer"):
            GaussianEnsemble(3, 2, hidden_sizes=(8,), weight_decay=(1e-4,) * 3)

    def test_log_var_softly_bounded(self) -> None:
        model = GaussianEnsemble(2, 3, num_members=2, hidden_sizes=(8,), seed=0)
        with torch.no_grad():
            model.layers[-1].weight.mul_(1000.0)
        _, log_var = model(torch.randn(200, 2) * 10)
        assert (log_var <= model.max_log_var + 1e-4).all()
        assert (log_var >= model.min_log_var - 1e-4).all()
        reg = model.bound_regularizer()
        assert math.isclose(float(reg.detach()), 0.01 * 3 * (0.5 + 10.0), rel_tol=1e-5)
        reg.backward()
        assert model.max_log_var.grad is not None and model.min_log_var.grad is not None

    def test_per_layer_weight_decay(self) -> None:
        model = GaussianEnsemble(
            2, 1, num_members=2, hidden_sizes=(4, 4), weight_decay=(0, 0, 1.0), seed=0
        )
        expected = 0.5 * model.layers[-1].weight.pow(2).sum()
        torch.testing.assert_close(model.weight_decay_loss(), expected)
        default = GaussianEnsemble(2, 1, hidden_sizes=(4, 4, 4, 4))
        assert len(default.weight_decay) == 5 and default.weight_decay[0] < default.weight_decay[-1]

    def test_deterministic_has_no_aleatoric_variance(self) -> None:
        model = GaussianEnsemble(2, 2, num_members=3, hidden_sizes=(8,), deterministic=True, seed=0)
        _, log_var = model(torch.randn(4, 2))
        assert torch.isneginf(log_var).all()
        pred = model.predict(torch.randn(4, 2))
        assert (pred.aleatoric_var == 0).all() and (pred.epistemic_var > 0).all()

    def test_randomized_prior_is_fixed_and_added(self) -> None:
        x, y = _toy(300, seed=3)
        model = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(16,), prior_scale=3.0, seed=0)
        names = {n for n, _ in model.named_parameters()}
        assert not any(n.startswith("prior_layers") for n in names)
        assert any(k.startswith("prior_layers") for k in model.state_dict())
        prior_before = [b.clone() for b in model.prior_layers.buffers()]
        with torch.no_grad():
            for layer in model.layers:
                layer.weight.zero_()
                layer.bias.zero_()
        far = torch.tensor([[10.0]])
        mean, _ = model(far)
        # With zeroed trainable weights the member means are exactly beta * prior(x).
        assert mean.abs().max() > 0 and mean.std(0).max() > 0
        EnsembleTrainer(model, max_epochs=3, min_steps=0, seed=0).fit(x, y)
        for before, after in zip(prior_before, model.prior_layers.buffers()):
            torch.testing.assert_close(before, after)

    def test_same_seed_same_weights(self) -> None:
        a = GaussianEnsemble(3, 2, hidden_sizes=(8,), seed=5, prior_scale=1.0)
        b = GaussianEnsemble(3, 2, hidden_sizes=(8,), seed=5, prior_scale=1.0)
        c = GaussianEnsemble(3, 2, hidden_sizes=(8,), seed=6, prior_scale=1.0)
        for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):
            assert torch.equal(va, vb), k
        assert not torch.equal(a.layers[0].weight, c.layers[0].weight)

    def test_state_dict_roundtrip_after_fit(self, tmp_path) -> None:
        x, y = _toy(300, seed=4)
        model = GaussianEnsemble(1, 1, num_members=4, num_elites=2, hidden_sizes=(16,), seed=0)
        EnsembleTrainer(model, max_epochs=5, min_steps=0, seed=0).fit(x, y)
        assert model.elite_indices.shape == (2,)
        torch.save(model.state_dict(), tmp_path / "ens.pt")
        fresh = GaussianEnsemble(1, 1, num_members=4, num_elites=2, hidden_sizes=(16,), seed=9)
        fresh.load_state_dict(torch.load(tmp_path / "ens.pt"))
        assert torch.equal(fresh.elite_indices, model.elite_indices)
        xt = torch.linspace(-4, 4, 50)[:, None]
        p, q = model.predict(xt), fresh.predict(xt)
        assert torch.equal(p.mean, q.mean) and torch.equal(p.total_var, q.total_var)


class TestEnsembleTrainer:
    def test_heteroscedastic_beats_homoscedastic_on_holdout(self, toy_fit) -> None:
        model, homo = toy_fit["model"], toy_fit["homo"]
        xt, yt = _toy(3000, seed=1)
        pred = model.predict(xt)
        nll_hetero = gaussian_nll(pred.mean, pred.total_var, yt)
        # Homoscedastic MLE: MSE-fitted means with the constant training residual variance.
        train_pred = homo.predict(toy_fit["x"])
        const_var = (train_pred.mean - toy_fit["y"]).pow(2).mean()
        homo_pred = homo.predict(xt)
        nll_homo = gaussian_nll(homo_pred.mean, const_var.expand_as(homo_pred.mean), yt)
        assert nll_hetero < nll_homo - 0.15, (nll_hetero, nll_homo)
        # The true noise model scores about 0.20 nats on this data.
        oracle = gaussian_nll(torch.sin(xt), _noise_std(xt).pow(2), yt)
        assert nll_hetero < oracle + 0.08, (nll_hetero, oracle)
        assert toy_fit["report"].holdout_nll < float(oracle) + 0.1

    def test_aleatoric_tracks_true_noise(self, toy_fit) -> None:
        model = toy_fit["model"]
        xt = torch.tensor([[-2.5], [-1.5], [-0.75], [0.75], [1.5], [2.5]])
        std = model.predict(xt).aleatoric_var.sqrt()
        true = _noise_std(xt)
        assert ((std - true).abs() / true < 0.25).all(), (std.flatten(), true.flatten())
        # Near the kink at 0 the net smooths the noise, but it is still the smallest there.
        std0 = model.predict(torch.zeros(1, 1)).aleatoric_var.sqrt()
        assert std0 < 0.75 * std[2] and std0 < 0.75 * std[3]
        assert std[2] < std[1] < std[0] and std[3] < std[4] < std[5]

    def test_epistemic_grows_far_from_data(self, toy_fit) -> None:
        model = toy_fit["model"]
        inside = model.predict(torch.linspace(-2.5, 2.5, 50)[:, None]).epistemic_var.mean()
        outside = model.predict(torch.tensor([[-9.0], [9.0]])).epistemic_var.mean()
        assert outside > 20 * inside, (float(outside), float(inside))

    def test_coverage_near_nominal(self, toy_fit) -> None:
        model = toy_fit["model"]
        xt, yt = _toy(4000, seed=2)
        pred = model.predict(xt)
        cal = calibration(pred.mean, pred.total_var, yt)
        assert abs(cal["coverage_50"] - 0.5) < 0.07, cal
        assert abs(cal["coverage_90"] - 0.9) < 0.05, cal
        assert cal["calibration_error"] < 0.06, cal
        report = toy_fit["report"]
        assert {"coverage_50", "coverage_90", "calibration_error"} <= set(report.extra)
        # The exact mixture NLL is finite and close to the moment-matched one here.
        mix = mixture_nll(pred.member_mean, pred.member_var, yt)
        assert abs(float(mix) - float(gaussian_nll(pred.mean, pred.total_var, yt))) < 0.1

    def test_report_and_elites(self, toy_fit) -> None:
        report, model = toy_fit["report"], toy_fit["model"]
        assert 0 < report.epochs < 300  # stopped early
        assert report.num_holdout == 400 and report.num_train == 1600
        ranked = torch.argsort(torch.tensor(report.member_holdout_nll)).tolist()
        assert report.elites == ranked[: model.num_elites]
        assert model.elite_indices.tolist() == report.elites
        assert report.holdout_mse < 0.5 * float(toy_fit["y"].var())

    def test_early_stopping_keeps_each_members_best(self) -> None:
        x, y = _toy(600, seed=5)
        model = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(32,), seed=0)
        # A large learning rate makes the holdout score noisy, so the last epoch is rarely
        # the best one.
        report = EnsembleTrainer(
            model, lr=3e-2, holdout_metric="mse", max_epochs=40, patience=40, seed=0
        ).fit(x, y)
        scores = torch.tensor([h["member_holdout_score"] for h in report.history])  # [T, E]
        final = torch.tensor(report.member_holdout_mse)
        assert (final <= scores.min(0).values / 0.99 + 1e-6).all()
        assert (final < scores[-1] + 1e-6).all()

    def test_warm_refit_with_step_checks_costs_less_and_fits_as_well(self) -> None:
        # a warm refit on many rows: holdout checks every few minibatches stop it after
        # `patience` checks without improvement, not `patience` full epochs, at the same NLL
        x, y = _toy(30000, seed=7)  # 24,000 training rows: 94 minibatches per epoch
        test_x, test_y = _toy(4000, seed=8)
        cold = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(32, 32), seed=0)
        cold_report = EnsembleTrainer(cold, seed=0).fit(x[:29000], y[:29000])
        state = {k: v.clone() for k, v in cold.state_dict().items()}

        def warm(**kwargs: object) -> tuple[float, int]:
            model = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(32, 32), seed=0)
            model.load_state_dict(state)
            trainer = EnsembleTrainer(model, seed=1, **kwargs)
            report = trainer.fit(x, y)
            nll = trainer.evaluate(test_x, test_y)[0][report.elites].mean()
            return float(nll), report.grad_steps

        per_epoch_nll, per_epoch_steps = warm()
        step_nll, step_steps = warm(eval_every=5)
        cold_nll = float(EnsembleTrainer(cold, seed=0).evaluate(test_x, test_y)[0][
            cold_report.elites].mean())  # fmt: skip
        assert per_epoch_steps >= 10 * 94  # patience: 10 epochs
        assert step_steps <= per_epoch_steps / 3
        assert step_nll <= cold_nll + 0.02 * abs(cold_nll)
        assert abs(step_nll - per_epoch_nll) <= 0.02 * abs(per_epoch_nll)

    def test_eval_every_checks_and_history(self) -> None:
        x, y = _toy(2000, seed=9)  # 1600 training rows: 7 minibatches per epoch
        model = GaussianEnsemble(1, 1, num_members=2, hidden_sizes=(8,), seed=0)
        report = EnsembleTrainer(model, eval_every=3, max_epochs=2, min_steps=0, seed=0).fit(x, y)
        # checks after minibatches 3 and 6 and at each epoch's end (7)
        assert [h["steps"] for h in report.history] == [3, 6, 7, 10, 13, 14]
        assert report.history[-1]["epoch"] == 2.0
        with pytest.raises(ValueError, match="eval_every"):
            EnsembleTrainer(model, eval_every=0)

    def test_bootstrap_switch(self) -> None:
        model = GaussianEnsemble(1, 1, num_members=3, hidden_sizes=(4,), seed=0)
        boot = EnsembleTrainer(model, seed=0).bootstrap_indices(100)
        assert boot.shape == (3, 100) and not torch.equal(boot[0], boot[1])
        assert boot[0].unique().numel() < 100  # drawn with replacement
        plain = EnsembleTrainer(model, bootstrap=False, seed=0).bootstrap_indices(100)
        assert (plain == torch.arange(100)).all()

    def test_same_seed_same_fit(self) -> None:
        x, y = _toy(300, seed=6)
        states = []
        for _ in range(2):
            model = GaussianEnsemble(1, 1, num_members=2, hidden_sizes=(8,), seed=3)
            EnsembleTrainer(model, max_epochs=4, min_steps=0, seed=3).fit(x, y)
            states.append(model.state_dict())
        for k in states[0]:
            assert torch.equal(states[0][k], states[1][k]), k

    def test_bad_data_raises(self) -> None:
        model = GaussianEnsemble(2, 1, num_members=2, hidden_sizes=(4,), seed=0)
        trainer = EnsembleTrainer(model, seed=0)
        x, y = torch.randn(50, 2), torch.randn(50, 1)
        bad = x.clone()
        bad[3, 1] = float("nan")
        with pytest.raises(ValueError, match="inputs contains NaN or inf"):
            trainer.fit(bad, y)
        bad_y = y.clone()
        bad_y[7] = float("inf")
        with pytest.raises(ValueError, match="targets contains NaN or inf"):
            trainer.fit(x, bad_y)
        with pytest.raises(ValueError, match="2 -> 1 features"):
            trainer.fit(torch.randn(50, 3), y)
        with pytest.raises(ValueError, match=r"inputs \[N, 2\]"):
            trainer.fit(x, y[:40])

    def test_trains_on_device(self, device: torch.device) -> None:
        x, y = _toy(200, seed=7)
        model = GaussianEnsemble(1, 1, num_members=2, hidden_sizes=(8,), device=device, seed=0)
        report = EnsembleTrainer(model, max_epochs=2, min_steps=0, seed=0).fit(
            x.to(device), y.to(device)
        )
        assert report.epochs == 2 and model.elite_indices.device.type == device.type
