"""Tests for ``mbrl train pets`` (torchrl_mbrl.pets.cli_main via torchrl_mbrl.cli.main)."""

from __future__ import annotations

import csv
import dataclasses
import importlib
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


# --- the one algorithm registry, read by `mbrl train` and the sweep --------------------------
def test_registry_is_the_cli_and_the_sweep_table() -> None:
    from torchrl_mbrl import registry, sweep
    from torchrl_mbrl.sweep import spec

    assert sweep.ALGORITHMS is registry.ALGORITHMS is spec.ALGORITHMS
    assert list(registry.ALGORITHMS) == ["pets", "pilco", "mbpo", "sac"]
    assert sorted(registry.train_commands()) == ["mbpo", "pets", "pilco"]
    for name, algo in registry.ALGORITHMS.items():
        assert algo.name == name
        config_cls, agent_cls = algo.config_cls(), algo.agent_cls()
        assert config_cls.algo == ("mbpo" if name == "sac" else name)
        assert algo.budget_field in config_cls.leaf_paths()
        assert algo.checkpoint_name() == agent_cls.checkpoint_name
        if algo.cli is not None:
            assert callable(importlib.import_module(algo.cli).cli_main)
    sac = registry.get("sac").make_config("InvertedPendulum-v5", {"steps": 7})
    assert sac.model_based is False and sac.steps == 7
    with pytest.raises(TypeError, match="multiple values"):  # a sweep cannot undo progress=False
        registry.get("pets").make_config("Pendulum-v1", {"progress": True}, progress=False)
    with pytest.raises(ValueError, match="choose one of pets, pilco, mbpo, sac"):
        registry.get("ppo")


def test_registry_builds_resumes_and_learns_through_the_agent_protocol(tmp_path) -> None:
    from torchrl_mbrl import registry
    from torchrl_mbrl.runs.agent import Agent

    algo = registry.get("pilco")
    config = algo.make_config("Pendulum-v1", {"trials": 1, "num_basis": 5, "opt_iters": 2,
                                              "horizon": 10, "gp_kwargs": {"fit_iters": 10}},
                              progress=False)
    agent = algo.build("Pendulum-v1", config, seed=0, device="cpu", out_dir=tmp_path / "run")
    assert isinstance(agent, Agent) and algo.learn_unit(agent) == 1
    agent = algo.learn(agent, 1)
    agent.write_checkpoint()
    loaded = algo.resume(tmp_path / "run", device="cpu", progress=False)
    assert isinstance(loaded, Agent)
    assert loaded.budget_done == agent.budget_done and loaded.history == agent.history


def test_train_cli_refuses_a_build_that_is_not_an_agent(tmp_path) -> None:
    from torchrl_mbrl._common.config import Config, option
    from torchrl_mbrl.runs.run_dir import train_cli

    @dataclasses.dataclass
    class Cfg(Config):
        episodes: int = option(1, help="episodes")

    with pytest.raises(TypeError, match="build returned a object, not an Agent: it lacks "
                                        "algo_name, budget_done"):
        train_cli(["--out", str(tmp_path)], prog="x", description="x", config_cls=Cfg,
                  default_env="E-v0", budget_field="episodes",
                  build=lambda args, cfg, out: object(), resume=lambda args, run_dir: None)
