"""examples/lenses_demo.py: the lenses separate a biased model and an overconfident ensemble."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

EXAMPLE_PATH = Path(__file__).resolve().parents[2] / "examples" / "lenses_demo.py"


@pytest.fixture(scope="module")
def demo() -> ModuleType:
    spec = importlib.util.spec_from_file_location("lenses_demo", EXAMPLE_PATH)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["lenses_demo"] = module
    spec.loader.exec_module(module)
    return module


class TestBiasedModel:
    """(a): one-step fidelity cannot tell the models apart; the exploitation gap can."""

    @pytest.fixture(scope="class")
    def out(self, demo: ModuleType) -> dict[str, dict[str, float]]:
        return demo.biased_model_demo(seed=0)

    def test_fidelity_and_uncertainty_are_alike(self, out: dict[str, dict[str, float]]) -> None:
        exact, biased = out["exact"], out["biased"]
        assert biased["fidelity/fresh_mse"] < 1.3 * exact["fidelity/fresh_mse"]
        assert biased["fidelity/fresh_nll"] < exact["fidelity/fresh_nll"] + 0.15
        for h in (1, 5, 10):
            key = f"fidelity/open_loop_rmse_h{h}"
            assert biased[key] < 1.15 * exact[key], key
        for key in ("uncertainty/coverage_50", "uncertainty/coverage_90"):
            assert abs(biased[key] - exact[key]) < 0.05, key
        assert biased["uncertainty/calibration_error"] < 0.05

    def test_the_exploitation_gap_separates_them(self, out: dict[str, dict[str, float]]) -> None:
        exact, biased = out["exact"], out["biased"]
        gap_exact, gap_biased = (m["decision/exploitation_gap"] for m in (exact, biased))
        assert abs(gap_exact) < 0.1  # an exact model promises what it gives
        # the biased model promised more than its plans gave: over half the realised cost
        assert gap_biased > 20 * abs(gap_exact)
        assert gap_biased > 0.5 * abs(biased["decision/realised_return"])
        # ... and the plans it chose are worse in the real system
        assert biased["decision/realised_return"] < exact["decision/realised_return"] - 1.0
        # where its plans take the system, its one-step error is far above the data's
        assert biased["plan_one_step_mse"] > 2.5 * biased["fidelity/fresh_mse"]

    def test_another_seed_agrees(self, demo: ModuleType) -> None:
        out = demo.biased_model_demo(seed=1, num_fresh=1000)
        assert out["biased"]["decision/exploitation_gap"] > 1.0
        assert abs(out["exact"]["decision/exploitation_gap"]) < 0.2
        ratio = out["biased"]["fidelity/fresh_mse"] / out["exact"]["fidelity/fresh_mse"]
        assert ratio < 1.3


class TestOverconfidentEnsemble:
    """(b): the overconfident ensemble's MSE does not flag it; its coverage on shifted data
    falls below the proper ensemble's. At seed 0; the contrast with the proper ensemble is
    seed-dependent (examples/benchmarks/results/lenses_demo.md has seeds 0-2)."""

    @pytest.fixture(scope="class")
    def out(self, demo: ModuleType) -> dict[str, dict[str, float]]:
        return demo.overconfident_ensemble_demo(seed=0)

    def test_mse_does_not_flag_it(self, out: dict[str, dict[str, float]]) -> None:
        for where in ("in", "shifted"):
            over, proper = out[f"overconfident / {where}"], out[f"proper / {where}"]
            assert over["fidelity/fresh_mse"] < 1.2 * proper["fidelity/fresh_mse"], where
        over_in, over_shift = out["overconfident / in"], out["overconfident / shifted"]
        assert over_shift["fidelity/fresh_mse"] < 2.5 * over_in["fidelity/fresh_mse"]

    def test_coverage_on_shifted_data_falls(self, out: dict[str, dict[str, float]]) -> None:
        over_in, over_shift = out["overconfident / in"], out["overconfident / shifted"]
        proper_shift = out["proper / shifted"]
        assert over_shift["uncertainty/coverage_90"] < over_in["uncertainty/coverage_90"] - 0.08
        assert over_shift["uncertainty/coverage_90"] < 0.8  # nominal 0.9
        assert over_shift["uncertainty/coverage_90"] < proper_shift["uncertainty/coverage_90"] - 0.1
        assert over_shift["uncertainty/coverage_50"] < proper_shift["uncertainty/coverage_50"] - 0.1
        # its intervals are narrower where they should be wider
        assert over_shift["uncertainty/sharpness"] < 0.5 * proper_shift["uncertainty/sharpness"]
