"""PILCO's three lenses: every trial row carries the keys (no holdout: the GP fits on all
data), the values that can be checked are right, and computing them changes nothing."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_mbrl.diagnostics.lenses import LENS_KEYS, OPEN_LOOP_HORIZONS, lens_keys
from torchrl_mbrl.pilco import PILCO

HORIZON = 10  # open-loop horizons 1, 5, 10 fit; 25 does not
TINY = dict(num_basis=3, opt_iters=2, horizon=HORIZON, gp_kwargs={"fit_iters": 5},
            progress=False)
TIMINGS = ("wall_time_s", "cpu_time_s", "fit_seconds", "opt_seconds")


def _expected_keys() -> set[str]:
    absent = {"fidelity/holdout_nll", "fidelity/holdout_mse"}
    absent |= {f"fidelity/open_loop_rmse_h{h}" for h in OPEN_LOOP_HORIZONS if h > HORIZON}
    return set(LENS_KEYS) - absent


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> PILCO:
    out = tmp_path_factory.mktemp("pilco") / "run"
    return PILCO("Pendulum-v1", seed=0, out_dir=out, **TINY).learn(2)


class TestPILCOLensRows:
    def test_trial_rows_carry_every_key_but_holdout(self, run: PILCO) -> None:
        random_row, *trials = run.history
        assert random_row["policy"] == "random" and lens_keys(random_row) == []
        assert len(trials) == 2
        for row in trials:
            assert set(lens_keys(row)) == _expected_keys()

    def test_keys_reach_progress_csv(self, run: PILCO) -> None:
        assert run.out_dir is not None
        with (Path(run.out_dir) / "progress.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert _expected_keys() <= set(rows[0])
        assert len(rows) == len(run.history) == 3  # the random rollout and two trials
        for row, logged in zip(rows[1:], run.history[1:], strict=True):
            for key in _expected_keys():
                assert math.isclose(float(row[key]), logged[key], rel_tol=1e-9), key

    def test_decision_is_cost_as_return(self, run: PILCO) -> None:
        for row in run.history[1:]:
            assert row["decision/predicted_return"] == -row["predicted_cost"]
            assert row["decision/realised_return"] == -row["realised_cost"]
            assert row["decision/exploitation_gap"] == pytest.approx(
                row["realised_cost"] - row["predicted_cost"]
            )
            assert 0.0 <= row["decision/off_support_fraction"] <= 1.0

    def test_fresh_nll_is_the_gp_test_nll_in_standardised_units(self, run: PILCO) -> None:
        # gp_test_nll scores the same predictive Gaussian in raw units; dividing targets by
        # the training targets' std s shifts the per-element NLL by -mean(log s) exactly.
        assert run.config.num_random_rollouts == 1  # trial i's GP saw rollouts 0 .. i-1
        for i, row in enumerate(run.history[1:]):
            y_train = torch.as_tensor(np.concatenate(run.targets[: i + 1]), dtype=torch.float64)
            shift = float(y_train.std(0).log().mean())
            assert row["fidelity/fresh_nll"] == pytest.approx(row["gp_test_nll"] - shift,
                                                              rel=1e-6, abs=1e-6)
            assert 0.0 <= row["uncertainty/coverage_50"] <= row["uncertainty/coverage_90"] <= 1

    def test_open_loop_rmse_compares_predicted_means_with_executed_states(
        self, run: PILCO
    ) -> None:
        with torch.no_grad():
            means, _, c_mean, _ = run.predict_trajectory()
        states = torch.stack(means).numpy().copy()  # [H + 1, D]
        actions = np.zeros((HORIZON, run.action_dim))
        ep = {"states": states, "actions": actions, "cost": float(c_mean.sum())}
        exact = run.trial_lenses(ep, means, float(c_mean.sum()))
        for h in (1, 5, 10):
            assert exact[f"fidelity/open_loop_rmse_h{h}"] == pytest.approx(0.0, abs=1e-12)
        assert exact["decision/exploitation_gap"] == pytest.approx(0.0, abs=1e-12)
        shifted = states.copy()
        shifted[:, 0] += 2 * np.pi  # Pendulum's angle: a full turn is no error
        shifted[:, 1] += 0.3  # the angular velocity: off by 0.3 in one of D = 2 dims
        off = run.trial_lenses({**ep, "states": shifted}, means, float(c_mean.sum()) - 1.0)
        for h in (1, 5, 10):
            assert off[f"fidelity/open_loop_rmse_h{h}"] == pytest.approx(0.3 / np.sqrt(2))
        assert off["decision/exploitation_gap"] == pytest.approx(1.0)  # realised cost higher


def test_lenses_do_not_change_the_run(run: PILCO, monkeypatch: pytest.MonkeyPatch) -> None:
    # the fixture's two trials with the lenses vs the same seed's two trials without them:
    # a lens that moved a stream or the GP would show in the second trial
    monkeypatch.setattr(PILCO, "trial_lenses", lambda self, *a, **k: {})
    without = PILCO("Pendulum-v1", seed=0, **TINY).learn(2)
    assert all(lens_keys(r) == [] for r in without.history)
    strip = [{k: v for k, v in r.items() if k not in TIMINGS and "/" not in k}
             for r in run.history]
    assert strip == [{k: v for k, v in r.items() if k not in TIMINGS}
                     for r in without.history]
    for a, b in zip(run.controller.state_dict().values(), without.controller.state_dict().values(),
                    strict=True):
        assert torch.equal(a, b)
    rng_a, rng_b = run._rng_state(), without._rng_state()
    assert rng_a.keys() == rng_b.keys()
    for key in rng_a:
        a, b = rng_a[key], rng_b[key]
        assert torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b, key
