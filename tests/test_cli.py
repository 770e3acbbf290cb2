"""Tests for ``mbrl train pets`` (torchrl_mbrl.pets.cli_main via torchrl_mbrl.cli.main)."""

from __future__ import annotations

import csv
import json

import pytest

from torchrl_mbrl import cli
from torchrl_mbrl.pets import DEFAULT_ENV, PRESETS, _parser, cli_main

TINY_FLAGS = [
    "--horizon", "4", "--iters", "2", "--candidates", "12", "--top-candidates", "3",
    "--particles", "2",
    "--ensemble-size", "2", "--hidden", "16", "--max-epochs", "3", "--no-progress",
    "--threads", "0",  # keep the test process's thread setting
]


def test_train_pets_writes_csv_png_and_model(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "pets", "--env", "Pendulum-v1", "--episodes", "2", "--seed", "0",
            "--out", str(out), "--max-episode-steps", "5", *TINY_FLAGS]
    assert cli.main(argv) == 0
    for name in ("progress.csv", "progress.json", "learning_curve.png", "config.json",
                 "model.pt", "summary.json"):
        assert (out / name).exists(), name
    with (out / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["episode"] for r in rows] == ["0", "1", "2"]  # one random, two planned
    assert rows[0]["random"] == "True" and float(rows[2]["plan_ms"]) > 0
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    config = json.loads((out / "config.json").read_text())
    assert config["planner"]["num_candidates"] == 12 and config["env_id"] == "Pendulum-v1"
    assert "run directory" in capsys.readouterr().out


def test_flags_reach_the_agent(tmp_path):
    out = tmp_path / "run"
    argv = ["--env", "Pendulum-v1", "--episodes", "1", "--out", str(out), "--max-episode-steps",
            "3", "--optimizer", "icem", "--objective", "cvar", "--cvar-level", "0.25",
            "--propagation", "ts1", "--disagreement-coef", "0.5", "--no-save", *TINY_FLAGS]
    assert cli_main(argv) == 0
    planner = json.loads((out / "config.json").read_text())["planner"]
    assert planner["optimizer"] == "icem" and planner["objective"] == "cvar"
    assert planner["cvar_level"] == 0.25 and planner["propagation"] == "ts1"
    assert planner["disagreement_coef"] == 0.5
    assert not (out / "model.pt").exists()


def test_defaults_are_the_swing_up_preset():
    args = _parser().parse_args([])
    assert args.env == DEFAULT_ENV == "mbrl/CartPoleSwingUp-v0"
    assert DEFAULT_ENV in PRESETS and PRESETS[DEFAULT_ENV]["episodes"] <= 10


def test_bad_flags_exit_with_usage(capsys):
    with pytest.raises(SystemExit) as err:
        cli_main(["--optimizer", "adam"])
    assert err.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
