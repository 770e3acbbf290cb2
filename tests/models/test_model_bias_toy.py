"""Tests for examples/model_bias_toy.py: the reference's printed numbers and the toy's logic."""

from __future__ import annotations

import doctest
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

EXAMPLE_PATH = Path(__file__).resolve().parents[2] / "examples" / "model_bias_toy.py"

# Printed by the reference text (MBPO section, "Worked example: fixed-controller branch
# evaluation under model bias"), steps 1..12, 4 decimals.
REFERENCE_RMSE = [
    0.1043, 0.1308, 0.1524, 0.1720, 0.1906, 0.1969,
    0.2177, 0.2192, 0.2189, 0.2201, 0.2241, 0.2226,
]  # fmt: skip
# "Coherent fixed-controller branch evaluation": k -> (true-best K, model-best K, score RMSE).
REFERENCE_BRANCHES = {1: (1.50, 1.30, 0.0516), 3: (1.55, 1.35, 0.0915), 12: (1.55, 1.35, 0.1234)}


@pytest.fixture(scope="module")
def toy() -> ModuleType:
    spec = importlib.util.spec_from_file_location("model_bias_toy", EXAMPLE_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    # dataclasses look the module up in sys.modules while the class body is processed.
    sys.modules[spec.name] = module
    try:
        spec.loader.exec_module(module)
        yield module
    finally:
        sys.modules.pop(spec.name, None)


class TestReferenceNumbers:
    def test_multistep_rmse_matches_reference(self, toy: ModuleType) -> None:
        err = toy.multistep_rmse()
        assert [round(float(x), 4) for x in err.biased_rmse] == REFERENCE_RMSE
        assert round(err.final_rmse, 4) == 0.2226
        assert round(err.gain_bias, 2) == 0.10

    def test_exact_model_has_zero_error_under_crn(self, toy: ModuleType) -> None:
        err = toy.multistep_rmse()
        np.testing.assert_array_equal(err.exact_rmse, 0.0)

    @pytest.mark.parametrize("k", sorted(REFERENCE_BRANCHES))
    def test_branch_evaluation_matches_reference(self, toy: ModuleType, k: int) -> None:
        ev = toy.branch_evaluation()
        true_k, model_k, score_rmse = REFERENCE_BRANCHES[k]
        assert round(float(ev.true_best_gain[k - 1]), 2) == true_k
        assert round(float(ev.model_best_gain[k - 1]), 2) == model_k
        assert round(float(ev.score_rmse[k - 1]), 4) == score_rmse

    def test_main_prints_reference_numbers(
        self, toy: ModuleType, capsys: pytest.CaptureFixture[str]
    ) -> None:
        assert toy.main([]) == 0
        out = capsys.readouterr().out
        assert "Final-step RMSE (12 steps): 0.2226" in out
        assert "B_hat - B_true = 0.10" in out
        for k, (true_k, model_k, score_rmse) in REFERENCE_BRANCHES.items():
            row = f"{k:>3}  {true_k:>11.2f}  {model_k:>12.2f}  {score_rmse:>10.4f}"
            assert row in out, row

    def test_docstring_examples_run(self, toy: ModuleType) -> None:
        result = doctest.testmod(toy, optionflags=doctest.NORMALIZE_WHITESPACE)
        assert result.attempted > 0
        assert result.failed == 0


class TestModelBiasLogic:
    def test_unbiased_model_has_no_error_or_score_gap(self, toy: ModuleType) -> None:
        err = toy.multistep_rmse(toy.TRUE_SYSTEM, toy.TRUE_SYSTEM)
        np.testing.assert_array_equal(err.biased_rmse, 0.0)
        ev = toy.branch_evaluation(toy.TRUE_SYSTEM, toy.TRUE_SYSTEM, num_branches=256)
        np.testing.assert_array_equal(ev.score_rmse, 0.0)
        np.testing.assert_array_equal(ev.true_best_gain, ev.model_best_gain)

    def test_sampled_rmse_tracks_population_rmse_and_saturates(self, toy: ModuleType) -> None:
        err = toy.multistep_rmse(num_trials=20000, horizon=40)
        np.testing.assert_allclose(err.biased_rmse, err.population_rmse, rtol=0.03)
        limit = 0.1 / np.sqrt(1 - 0.9**2)  # stationary std of e' = 0.9 e + 0.1 a
        assert err.population_rmse[-1] == pytest.approx(limit, rel=1e-3)
        assert np.all(np.diff(err.population_rmse) > 0)

    def test_unstable_drift_compounds_without_bound(self, toy: ModuleType) -> None:
        true_system = toy.LinearSystem(A=1.1, B=0.5)
        model = toy.LinearSystem(A=1.1, B=0.6)
        rmse = toy.population_rmse(true_system, model, 30)
        assert rmse[-1] > 10 * rmse[0]
        stable = toy.population_rmse(toy.TRUE_SYSTEM, toy.BIASED_MODEL, 30)
        assert stable[-1] < 2.5 * stable[0]

    def test_gain_order_does_not_change_scores(self, toy: ModuleType) -> None:
        # Common random numbers: every candidate sees the same starts and noise, so scores do
        # not depend on which gains are evaluated or in which order.
        rng = np.random.default_rng(1)
        starts = rng.normal(size=128)
        noise = 0.05 * rng.normal(size=(5, 128))
        gains = np.linspace(0.0, 2.0, 9)
        perm = rng.permutation(gains.size)
        full = toy.cumulative_branch_scores(toy.TRUE_SYSTEM, gains, starts, noise)
        permuted = toy.cumulative_branch_scores(toy.TRUE_SYSTEM, gains[perm], starts, noise)
        np.testing.assert_allclose(permuted, full[:, perm], rtol=0, atol=1e-12)
        single = toy.cumulative_branch_scores(toy.TRUE_SYSTEM, gains[3:4], starts, noise)
        np.testing.assert_allclose(single[:, 0], full[:, 3], rtol=0, atol=1e-12)

    def test_branch_scores_match_a_hand_rollout(self, toy: ModuleType) -> None:
        system = toy.LinearSystem(A=0.8, B=0.4)
        starts = np.array([1.0, -2.0])
        noise = np.array([[0.1, 0.0], [0.0, -0.1]])
        gain = 1.5
        expected = []
        s, cost = starts.copy(), np.zeros(2)
        for eps in noise:
            a = -gain * s
            s = 0.8 * s + 0.4 * a + eps
            cost += s**2 + 0.05 * a**2
            expected.append(-cost.mean())
        scores = toy.cumulative_branch_scores(system, np.array([gain]), starts, noise)
        np.testing.assert_allclose(scores[:, 0], expected, rtol=1e-12)

    def test_overestimated_gain_prefers_smaller_controller(self, toy: ModuleType) -> None:
        ev = toy.branch_evaluation()
        assert np.all(ev.model_best_gain < ev.true_best_gain)
        assert np.all(ev.true_regret > 0)
        # Longer coherent branches expose the scores to more of the model's bias.
        assert np.all(np.diff(ev.score_rmse) > 0)

    def test_seed_controls_the_draws(self, toy: ModuleType) -> None:
        a = toy.multistep_rmse(seed=5).biased_rmse
        np.testing.assert_array_equal(a, toy.multistep_rmse(seed=5).biased_rmse)
        assert not np.allclose(a, toy.multistep_rmse(seed=6).biased_rmse)

    def test_bad_input_raises(self, toy: ModuleType) -> None:
        with pytest.raises(ValueError, match="must match"):
            toy.cumulative_branch_scores(
                toy.TRUE_SYSTEM, np.array([1.0]), np.zeros(3), np.zeros((2, 4))
            )
        with pytest.raises(ValueError, match="horizon >= 1"):
            toy.multistep_rmse(horizon=0)
        with pytest.raises(ValueError, match="drift A"):
            toy.population_rmse(toy.TRUE_SYSTEM, toy.LinearSystem(A=0.8, B=0.6), 3)
