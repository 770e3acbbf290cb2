"""The three-lens metrics (torchrl_mbrl.diagnostics.lenses): each one responds to what it is meant
to see."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_mbrl.diagnostics.lenses import (
    LENS_KEYS,
    LENS_PREFIXES,
    decision_metrics,
    model_lens_metrics,
    model_spread,
    off_support_fraction,
    open_loop_metrics,
    rank_correlation,
    uncertainty_metrics,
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
