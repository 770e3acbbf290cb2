"""Tests for ``mbrl train pets`` (torchrl_mbrl.pets.cli_main via torchrl_mbrl.cli.main)."""

from __future__ import annotations

import csv
import json

import pytest

from torchrl_mbrl import cli
from torchrl_mbrl.pets import DEFAULT_ENV, PETS, PETSConfig, cli_main

TINY_FLAGS = [
    "--horizon", "4", "--iters", "2", "--candidates", "12", "--top-candidates", "3",
    "--particles", "2",
    "--ensemble-size", "2", "--hidden", "16", "--max-epochs", "3", "--no-progress",
    "--threads", "0",  # keep the test process's thread setting
]


def test_train_pets_writes_the_run_directory(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "pets", "--env", "Pendulum-v1", "--episodes", "2", "--seed", "0",
            "--out", str(out), "--max-episode-steps", "5", *TINY_FLAGS]
    assert cli.main(argv) == 0
    for name in ("progress.csv", "progress.json", "learning_curve.png", "config.json",
                 "agent.pt", "summary.json"):
        assert (out / name).exists(), name
    with (out / "progress.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [r["episode"] for r in rows] == ["0", "1", "2"]  # one random, two planned
    assert rows[0]["random"] == "True" and float(rows[2]["plan_ms"]) > 0
    assert (out / "learning_curve.png").read_bytes()[:4] == b"\x89PNG"
    config = PETSConfig.from_dict(json.loads((out / "config.json").read_text()))
    assert config == PETSConfig.preset("Pendulum-v1").replace(
        episodes=2, max_episode_steps=5, planning_horizon=4, optim_steps=2, num_candidates=12,
        top_k=3, num_particles=2, num_members=2, hidden_sizes=(16,), max_epochs=3,
        progress=False,
    )
    summary = json.loads((out / "summary.json").read_text())
    assert summary["env_id"] == "Pendulum-v1" and summary["episodes"] == 2
    printed = capsys.readouterr().out
    assert "run directory" in printed and "episode   2" in printed


def test_flags_reach_the_agent(tmp_path):
    out = tmp_path / "run"
    argv = ["--env", "Pendulum-v1", "--episodes", "1", "--out", str(out), "--max-episode-steps",
            "3", "--optimizer", "icem", "--objective", "cvar", "--cvar-level", "0.25",
            "--propagation", "ts1", "--disagreement-coef", "0.5", "--bf16", *TINY_FLAGS,
            "--ensemble-size", "3", "--elites", "2"]
    assert cli_main(argv) == 0
    agent = PETS.load(out)
    settings = agent.planner.settings()
    assert settings["optimizer"] == "icem" and settings["objective"] == "cvar"
    assert settings["cvar_level"] == 0.25 and settings["propagation"] == "ts1"
    assert settings["disagreement_coef"] == 0.5 and settings["top_k"] == 3
    assert agent.planner.autocast_dtype is not None
    # --elites is the ensemble's elite members (CEM's top-k is --top-candidates)
    assert agent.model.num_members == 3 and agent.model.ensemble.num_elites == 2


def test_default_run_is_the_constructors_agent(tmp_path, monkeypatch):
    # `mbrl train pets` and PETS(DEFAULT_ENV) used to build two different agents (the CLI
    # the preset, the constructor the paper's setting).
    monkeypatch.chdir(tmp_path)
    assert cli_main(["--episodes", "0", "--no-progress", "--threads", "0"]) == 0
    run = tmp_path / "runs" / "pets" / "mbrl_CartPoleSwingUp-v0-s0"
    saved = PETSConfig.from_dict(json.loads((run / "config.json").read_text()))
    assert DEFAULT_ENV == "mbrl/CartPoleSwingUp-v0"
    assert saved == PETS(DEFAULT_ENV, episodes=0, progress=False).config
    assert saved.replace(episodes=10, progress=True) == PETSConfig.preset(DEFAULT_ENV)
    assert (run / "agent.pt").exists()


def test_resume_continues_and_refuses_new_settings(tmp_path, capsys):
    out = tmp_path / "run"
    base = ["--env", "Pendulum-v1", "--max-episode-steps", "3", *TINY_FLAGS]
    assert cli_main([*base, "--episodes", "1", "--out", str(out)]) == 0
    assert cli_main(["--resume", str(out), "--episodes", "2", "--no-progress"]) == 0
    rows = json.loads((out / "progress.json").read_text())
    assert [r["episode"] for r in rows] == [0, 1, 2]
    assert PETS.load(out).config.episodes == 2
    assert cli_main(["--resume", str(out)]) == 0
    assert "already has 2 of 2 episodes" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        cli_main(["--resume", str(out), "--horizon", "7"])
    assert err.value.code == 2 and "--horizon" in capsys.readouterr().err


def test_bad_flags_exit_with_usage(capsys):
    with pytest.raises(SystemExit) as err:
        cli_main(["--optimizer", "adam"])
    assert err.value.code == 2
    assert "invalid choice" in capsys.readouterr().err
