"""The three-lens metrics (torchrl_mbrl.diagnostics.lenses) and their probes
(torchrl_mbrl.diagnostics.probes): each one responds to what it is meant to see, and the one
orchestration (lens_row) assembles them as every algorithm's row."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.diagnostics.lenses import (
    LENS_KEYS,
    LENS_PREFIXES,
    DecisionEvidence,
    decision_metrics,
    fidelity_metrics,
    lens_row,
    model_lens_metrics,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
    rank_correlation,
    uncertainty_metrics,
)
from torchrl_mbrl.diagnostics.probes import (
    FreshPrediction,
    LensModel,
    fresh_prediction,
    pooled_open_loop_metrics,
    spread_score,
)
from torchrl_mbrl.models import DynamicsModel


def _data(n: int, low: float, high: float, seed: int) -> tuple[torch.Tensor, ...]:
    g = torch.Generator().manual_seed(seed)
    obs = low + (high - low) * torch.rand(n, 2, generator=g)
    act = low + (high - low) * torch.rand(n, 1, generator=g)
    nxt = obs + 0.1 * torch.sin(3 * obs) + 0.2 * act + 0.01 * torch.randn(n, 2, generator=g)
    return obs, act, nxt


@pytest.fixture(scope="module")
def fitted() -> DynamicsModel:
    model = DynamicsModel(2, 1, num_members=5, num_elites=5, hidden_sizes=(64, 64), seed=0,
                          trainer_kwargs={"max_epochs": 150, "patience": 20})
    model.fit(*_data(1500, -1.0, 1.0, seed=0))
    return model


def test_keys_are_grouped_by_the_three_lenses() -> None:
    assert {k.split("/")[0] for k in LENS_KEYS} == set(LENS_PREFIXES)


def test_calibrated_gaussian_covers_its_levels_and_a_shrunk_one_does_not() -> None:
    g = torch.Generator().manual_seed(1)
    y = torch.randn(20000, 3, generator=g)
    zero, one = torch.zeros_like(y), torch.ones_like(y)
    good = uncertainty_metrics(zero, one, y)
    assert abs(good["uncertainty/coverage_90"] - 0.9) < 0.01
    assert good["uncertainty/calibration_error"] < 0.01
    over = uncertainty_metrics(zero, 0.1 * one, y)  # std shrunk by sqrt(10)
    assert over["uncertainty/coverage_90"] < 0.5
    assert over["uncertainty/calibration_error"] > 0.2
    assert over["uncertainty/sharpness"] == pytest.approx(math.sqrt(0.1), rel=1e-5)


def test_rank_correlation_sees_whether_spread_ranks_errors() -> None:
    g = torch.Generator().manual_seed(2)
    std = 0.1 + torch.rand(5000, 1, generator=g)
    y = std * torch.randn(5000, 1, generator=g)
    informative = uncertainty_metrics(torch.zeros_like(y), std.pow(2), y)
    flat = uncertainty_metrics(torch.zeros_like(y), torch.ones_like(y), y,
                               spread=torch.rand(5000, generator=g))
    assert informative["uncertainty/error_rank_corr"] > 0.3
    assert abs(flat["uncertainty/error_rank_corr"]) < 0.05
    assert math.isnan(rank_correlation(torch.ones(10), torch.arange(10.0)))


def test_exploitation_gap_sign() -> None:
    d = decision_metrics(predicted_return=-100.0, realised_return=-300.0)
    assert d["decision/exploitation_gap"] == 200.0  # the model promised more than it gave


def test_fresh_shifted_data_shows_in_fidelity_and_off_support(fitted: DynamicsModel) -> None:
    inside = model_lens_metrics(fitted, *_data(400, -1.0, 1.0, seed=3))
    shifted = model_lens_metrics(fitted, *_data(400, 2.0, 3.0, seed=4))
    assert set(inside) <= set(LENS_KEYS)
    assert shifted["fidelity/fresh_mse"] > 10 * inside["fidelity/fresh_mse"]
    assert shifted["fidelity/fresh_nll"] > inside["fidelity/fresh_nll"] + 1.0
    train_obs, train_act, _ = _data(1500, -1.0, 1.0, seed=0)
    ref = model_spread(fitted, train_obs, train_act)
    on = off_support_fraction(model_spread(fitted, *_data(400, -1.0, 1.0, seed=5)[:2]), ref)
    off = off_support_fraction(model_spread(fitted, *_data(400, 2.0, 3.0, seed=6)[:2]), ref)
    assert on < 0.15 and off > 0.8


def test_open_loop_error_grows_with_horizon_along_a_trajectory(fitted: DynamicsModel) -> None:
    g = torch.Generator().manual_seed(7)
    obs = [torch.tensor([0.2, -0.3])]
    acts = 0.5 * torch.randn(30, 1, generator=g).clamp(-1, 1)
    for a in acts:
        o = obs[-1]
        obs.append(o + 0.1 * torch.sin(3 * o) + 0.2 * a + 0.01 * torch.randn(2, generator=g))
    gen = torch.Generator().manual_seed(0)
    m = open_loop_metrics(fitted, torch.stack(obs), acts, generator=gen)
    assert sorted(m) == [f"fidelity/open_loop_rmse_h{h}" for h in (1, 10, 25, 5)]
    assert m["fidelity/open_loop_rmse_h1"] < m["fidelity/open_loop_rmse_h25"]
    assert m["fidelity/open_loop_rmse_h1"] < 0.05


def _trajectory(steps: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    obs = [torch.tensor([0.2, -0.3])]
    acts = 0.5 * torch.randn(steps, 1, generator=g).clamp(-1, 1)
    for a in acts:
        o = obs[-1]
        obs.append(o + 0.1 * torch.sin(3 * o) + 0.2 * a + 0.01 * torch.randn(2, generator=g))
    return torch.stack(obs), acts


class TestLensRow:
    def test_fresh_keys_are_the_metrics_of_the_models_prediction(
        self, fitted: DynamicsModel
    ) -> None:
        # the composition PETS and MBPO ran before the orchestration, written out
        obs, act, nxt = _data(300, -1.0, 1.0, seed=8)
        pred = fitted.predict(obs, act)
        scale = fitted.target_std[: fitted.obs_dim]
        expected = fidelity_metrics(pred.next_obs_mean, pred.total_var, nxt, scale=scale)
        expected.update(uncertainty_metrics(
            pred.next_obs_mean, pred.total_var, nxt, scale=scale,
            spread=spread_score(pred.epistemic_var, scale),
        ))
        assert isinstance(fitted, LensModel)
        fresh = fresh_prediction(fitted, obs, act, nxt)
        assert lens_row(fresh) == expected == model_lens_metrics(fitted, obs, act, nxt)
        assert fresh_prediction(fitted, obs[:0], act[:0], nxt[:0]) is None
        assert model_lens_metrics(fitted, obs[:0], act[:0], nxt[:0]) == {}

    def test_pieces_in_order_and_the_off_support_rule(self) -> None:
        fresh = FreshPrediction(mean=torch.zeros(5, 2), var=torch.ones(5, 2),
                                target=torch.ones(5, 2), epistemic_var=torch.ones(5, 2))
        open_loop = {"fidelity/open_loop_rmse_h1": 0.25}
        ref = torch.linspace(0.0, 1.0, 101)  # 95th percentile: 0.95
        row = lens_row(fresh, open_loop=open_loop, decision=DecisionEvidence(
            -10.0, -12.5, query_spread=torch.tensor([0.1, 0.5, 0.96, 3.0]), reference_spread=ref))
        prefixes = [k.split("/")[0] for k in row]
        assert prefixes == ["fidelity"] * 2 + ["uncertainty"] * 5 + ["fidelity", "decision",
                                                                       "decision", "decision",
                                                                       "decision"]
        assert row["fidelity/open_loop_rmse_h1"] == 0.25
        assert row["decision/exploitation_gap"] == 2.5
        assert row["decision/off_support_fraction"] == 0.5  # 0.96 and 3.0 exceed 0.95
        # no spreads: no off-support key (MBPO without reference rows); empty: nan (PETS)
        assert "decision/off_support_fraction" not in lens_row(decision=DecisionEvidence(1, 0))
        empty = lens_row(decision=DecisionEvidence(1, 0, torch.zeros(0), ref))
        assert math.isnan(empty["decision/off_support_fraction"])
        assert lens_row() == {} and lens_row(open_loop={}) == {}


class TestProbes:
    def test_model_spread_inf_marks_nonfinite_rows(self, fitted: DynamicsModel) -> None:
        obs, act, _ = _data(6, -1.0, 1.0, seed=9)
        obs[1, 0] = math.nan
        act[4, 0] = math.inf
        spread = model_spread(fitted, obs, act, nonfinite="inf")
        assert spread.device.type == "cpu" and spread.shape == (6,)
        finite = torch.tensor([True, False, True, True, False, True])
        assert torch.isinf(spread[~finite]).all()
        torch.testing.assert_close(spread[finite], model_spread(fitted, obs[finite], act[finite]))
        with pytest.raises(NonFiniteError):
            model_spread(fitted, obs, act)
        with pytest.raises(ValueError, match="nonfinite"):
            model_spread(fitted, obs, act, nonfinite="nan")  # type: ignore[arg-type]

    def test_pooled_open_loop_weights_each_piece_by_its_windows(
        self, fitted: DynamicsModel
    ) -> None:
        obs, act = _trajectory(21, seed=10)
        # pieces of 12 and 8 steps (horizons 1, 5, 10 with 3 windows; 1, 5 with 4 windows), a
        # piece of 0 steps (no horizon) and a diverging one (skipped): rolled in this order
        pieces = [(obs[:13], act[:12]), (obs[13:22], act[13:21]), (obs[12:13], act[12:12])]
        nan_piece = (torch.full((7, 2), math.nan), act[:6])
        pooled = pooled_open_loop_metrics(fitted, [*pieces, nan_piece],
                                          generator=torch.Generator().manual_seed(0))
        gen = torch.Generator().manual_seed(0)
        a = open_loop_metrics(fitted, *pieces[0], generator=gen)
        b = open_loop_metrics(fitted, *pieces[1], generator=gen)
        assert sorted(a) == ["fidelity/open_loop_rmse_h1", "fidelity/open_loop_rmse_h10",
                             "fidelity/open_loop_rmse_h5"] and sorted(b) == sorted(a)[::2]
        for h in (1, 5):
            key = f"fidelity/open_loop_rmse_h{h}"
            assert pooled[key] == pytest.approx(math.sqrt((3 * a[key] ** 2 + 4 * b[key] ** 2) / 7))
        assert pooled["fidelity/open_loop_rmse_h10"] == a["fidelity/open_loop_rmse_h10"]
        assert list(pooled) == [f"fidelity/open_loop_rmse_h{h}" for h in (1, 5, 10)]
