"""The per-run lens report (torchrl_mbrl.diagnostics.report): figures, lenses.md, trends, errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from torchrl_mbrl.diagnostics.lenses import LENS_KEYS
from torchrl_mbrl.diagnostics.report import lens_trends, main, report_run

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _pets_rows() -> list[dict[str, Any]]:
    """A random episode (no lens keys) then five planned ones: fidelity improves, the
    exploitation gap grows, coverage falls."""
    rows: list[dict[str, Any]] = [
        {"episode": 0, "env_steps": 200, "return": 1.0, "random": True, "holdout_nll": 0.3}
    ]
    for i in range(1, 6):
        row: dict[str, Any] = {"episode": i, "env_steps": 200 * (i + 1), "return": 10.0 * i,
                               "random": False}
        for key in LENS_KEYS:
            row[key] = 0.5
        row.update({
            "fidelity/fresh_mse": 0.41 / i, "fidelity/holdout_mse": 0.2 / i,
            "uncertainty/coverage_90": 0.92 - 0.1 * i,
            "decision/predicted_return": 10.0 * i + 3.0 * i * i,
            "decision/realised_return": 10.0 * i,
            "decision/exploitation_gap": 3.0 * i * i,
            "uncertainty/error_rank_corr": None,  # undefined (NaN written as null)
            "plan_return_predicted": 2.0, "plan_return_realised": 1.0, "plan_return_gap": 1.0,
        })
        rows.append(row)
    return rows


def _write(run_dir: Path, rows: list[dict[str, Any]]) -> Path:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "progress.json").write_text(json.dumps(rows))
    return run_dir


@pytest.fixture(scope="module")
def pets_report(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[Path]]:
    run = _write(tmp_path_factory.mktemp("report") / "pets-s0", _pets_rows())
    return run, report_run(run)


def _decision_rows() -> list[dict[str, Any]]:
    return [{"epoch": e, "env_steps": 1000 * (e + 1), "decision/exploitation_gap": 5.0 + e,
             "decision/off_support_fraction": 0.05} for e in range(3)]


class TestReportRun:
    def test_writes_three_pngs_and_markdown(self, pets_report: tuple[Path, list[Path]]) -> None:
        run, paths = pets_report
        names = [p.name for p in paths]
        assert names == ["lens_fidelity.png", "lens_uncertainty.png", "lens_decision.png",
                         "lenses.md"]
        for p in paths[:3]:
            assert p.parent == run
            data = p.read_bytes()
            assert data.startswith(PNG_MAGIC) and len(data) > 5000
        assert not list(run.glob("*.tmp*"))  # atomic writes leave no temp file

    def test_markdown_trends_name_the_right_direction(
        self, pets_report: tuple[Path, list[Path]]
    ) -> None:
        md = pets_report[1][-1].read_text()
        assert "fidelity/fresh_mse fell 0.41 -> 0.082" in md
        assert "decision/exploitation_gap rose 3 -> 75 (further from 0)" in md
        assert "uncertainty/coverage_90 fell 0.82 -> 0.42" in md
        assert "fidelity/holdout_nll stayed 0.5 -> 0.5" in md
        # one table row per planned episode per lens; the random episode has none
        fidelity = md.split("## fidelity")[1].split("## uncertainty")[0]
        table = [ln for ln in fidelity.splitlines() if ln.startswith("| ") and "episode" not in ln]
        assert len(table) == 5
        assert table[0].startswith("| 1 | 400 |")
        assert "![decision](lens_decision.png)" in md
        assert "| off_support_fraction | plan_return_predicted | plan_return_realised |" in md
        assert "plan_return" not in md.split("## fidelity")[0]  # not a lens key: no trend

    def test_pilco_rows_without_holdout_keys(self, tmp_path: Path) -> None:
        rows = [{"trial": t, "env_steps": 40 * (t + 1), "return": -float(t),
                 "fidelity/fresh_nll": 2.0 - t, "fidelity/fresh_mse": 1.0 / (t + 1),
                 "fidelity/open_loop_rmse_h10": 0.3, "uncertainty/coverage_50": 0.5,
                 "decision/predicted_return": -3.0, "decision/realised_return": -4.0,
                 "decision/exploitation_gap": 1.0}
                for t in range(1, 4)]
        run = _write(tmp_path / "pilco", rows)
        paths = report_run(run)
        assert len(paths) == 4
        md = paths[-1].read_text()
        assert "holdout" not in md.split("## Trends")[1]
        assert "| trial | env_steps | fresh_nll |" in md

    def test_mbpo_rows_and_a_lens_without_keys(self, tmp_path: Path) -> None:
        paths = report_run(_write(tmp_path / "mbpo", _decision_rows()))
        assert [p.name for p in paths] == ["lens_decision.png", "lenses.md"]
        assert "**fidelity**: no keys logged" in paths[-1].read_text()

    def test_no_progress_json_is_a_clear_error(self, tmp_path: Path) -> None:
        with pytest.raises(FileNotFoundError, match=r"no progress\.json"):
            report_run(tmp_path)
        with pytest.raises(FileNotFoundError, match="not a directory"):
            report_run(tmp_path / "missing")

    def test_rows_without_lens_keys_are_a_clear_error(self, tmp_path: Path) -> None:
        run = _write(tmp_path / "old", [{"episode": 0, "env_steps": 10, "return": 1.0,
                                         "holdout_nll": 0.2}])
        with pytest.raises(ValueError, match="carries a lens key"):
            report_run(run)

    def test_module_entry_point(self, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
        run = _write(tmp_path / "cli", _decision_rows())
        assert main([str(run)]) == 0
        out = capsys.readouterr().out
        assert "lens_decision.png" in out and "exploitation_gap rose 5 -> 7" in out
        with pytest.raises(SystemExit) as exc:
            main([str(tmp_path)])
        assert exc.value.code == 2 and "no progress.json" in capsys.readouterr().err

    def test_runs_as_a_module(self) -> None:
        # `python -m torchrl_mbrl.diagnostics.report` reaches main(): --help needs no run dir
        out = subprocess.run([sys.executable, "-m", "torchrl_mbrl.diagnostics.report", "--help"],
                             capture_output=True, text=True, check=True).stdout
        assert "RUN_DIR" in out or "run_dir" in out


def test_trend_tolerance() -> None:
    rows = [{"uncertainty/sharpness": 1.0}, {"uncertainty/sharpness": 1.04}]
    assert lens_trends(rows)["uncertainty"] == "uncertainty/sharpness stayed 1 -> 1.04"
    assert lens_trends(rows, rel_tol=0.01)["uncertainty"].startswith("uncertainty/sharpness rose")


def test_open_loop_profiles_pick_first_middle_last() -> None:
    from torchrl_mbrl.diagnostics.report import _open_loop_profiles

    rows = [{"env_steps": 100 * i, **{f"fidelity/open_loop_rmse_h{h}": h / i for h in
                                      (1, 5, 10)}} for i in range(1, 6)]
    profiles = _open_loop_profiles([{"env_steps": 0}, *rows])
    assert [p[0] for p in profiles] == ["env_steps 100", "env_steps 300", "env_steps 500"]
    assert profiles[-1][1] == [1, 5, 10] and profiles[-1][2] == pytest.approx([0.2, 1.0, 2.0])
