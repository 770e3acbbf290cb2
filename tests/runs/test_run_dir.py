"""RunLogger (shared run directories) and the `mbrl` CLI dispatcher."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import pytest

from torchrl_mbrl import cli
from torchrl_mbrl.runs.run_dir import RunLogger


class TestRunLogger:
    def test_rows_roundtrip_csv_json_png(self, tmp_path: Path) -> None:
        log = RunLogger(tmp_path / "run", config={"algo": "pets", "seed": 3})
        log.log({"episode": 0, "env_steps": 40, "return": -3.5})
        log.log({"episode": 1, "env_steps": 80, "return": 1.25, "success": True})
        png = log.plot()
        assert json.loads((tmp_path / "run" / "config.json").read_text()) == {
            "algo": "pets",
            "seed": 3,
        }
        rows = json.loads(log.json_path.read_text())
        assert [r["return"] for r in rows] == [-3.5, 1.25]
        with log.csv_path.open() as f:
            csv_rows = list(csv.DictReader(f))
        # a key first seen in a later row becomes a column, empty for earlier rows
        assert csv_rows[0]["success"] == "" and csv_rows[1]["success"] == "True"
        assert float(csv_rows[1]["env_steps"]) == 80
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    def test_non_finite_values_are_null_in_json(self, tmp_path: Path) -> None:
        log = RunLogger(tmp_path)
        log.log({"env_steps": 1, "return": math.nan})
        assert json.loads(log.json_path.read_text())[0]["return"] is None
        log.plot()  # rows without a finite y are skipped, not a crash


class TestCli:
    def test_unknown_algorithm_is_a_usage_error(self, capsys: pytest.CaptureFixture) -> None:
        with pytest.raises(SystemExit) as err:
            cli.main(["train", "dqn"])
        assert err.value.code == 2
        assert "invalid choice" in capsys.readouterr().err

    def test_dispatches_to_algorithm_module(self, monkeypatch: pytest.MonkeyPatch) -> None:
        seen: list[list[str]] = []

        class _Fake:
            @staticmethod
            def cli_main(argv: list[str]) -> int:
                seen.append(argv)
                return 0

        monkeypatch.setattr(cli.importlib, "import_module", lambda name: _Fake)
        assert cli.main(["train", "pets", "--episodes", "2"]) == 0
        assert seen == [["--episodes", "2"]]
