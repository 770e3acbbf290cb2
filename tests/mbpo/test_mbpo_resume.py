"""MBPO's config, run directory and resume: presets, history rows, kill -9 and resume."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from sb3_mbrl import MBPO, MBPOConfig
from sb3_mbrl.mbpo import STREAMS, cli_main, stream_seeds

# A small Pendulum run (episodes of 200 steps, epochs of 100): the epoch-end checkpoints at
# 100 and 300 fall mid-episode, those at 200 and 400 on an episode end.
FLAGS = [
    "--env", "Pendulum-v1", "--seed", "0", "--no-progress", "--epoch-length", "100",
    "--model-train-freq", "100", "--rollout-schedule", "1", "--rollout-batch-size", "32",
    "--ensemble-size", "2", "--elites", "1", "--hidden", "8", "--max-epochs", "2",
    "--gradient-steps", "1", "--learning-starts", "100", "--batch-size", "32",
    "--net-arch", "8", "--eval-episodes", "1",
]  # fmt: skip
SMALL = dict(
    epoch_length=100, model_train_freq=100, rollout_schedule=1, rollout_batch_size=32,
    num_members=2, num_elites=1, hidden_sizes=(8,), max_epochs=2, gradient_steps=1,
    learning_starts=100, batch_size=32, net_arch=(8,), eval_episodes=1,
)  # fmt: skip

SMALL_CONFIG = {**SMALL, "rollout_schedule": (1,)}  # MBPOConfig fields (the schedule a tuple)

KILL_AT = """
import os, signal, sys
from sb3_mbrl.mbpo import MBPO, cli_main

on_step = MBPO._on_step

def on_step_then_die(self):  # SIGKILL in the middle of an episode and of an epoch
    on_step(self)
    if self.num_timesteps == int(sys.argv[1]):
        os.kill(os.getpid(), signal.SIGKILL)

MBPO._on_step = on_step_then_die
cli_main(sys.argv[2:])
"""


def _rows(run: Path) -> list[dict[str, Any]]:
    rows = json.loads((run / "progress.json").read_text())
    with (run / "progress.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [float(r["return"]) for r in table] == pytest.approx([r["return"] for r in rows])
    assert [int(r["epoch"]) for r in table] == [r["epoch"] for r in rows]
    return rows


def _params(agent: MBPO) -> dict[str, torch.Tensor]:
    out = {f"policy.{k}": v for k, v in agent.policy.state_dict().items()}
    out.update({f"dynamics.{k}": v for k, v in agent.dynamics_model.state_dict().items()})
    return out


class TestKillAndResume:
    def test_sigkill_mid_episode_then_resume_is_the_uninterrupted_run(
        self, tmp_path: Path
    ) -> None:
        full, killed = tmp_path / "full", tmp_path / "killed"
        assert cli_main([*FLAGS, "--steps", "300", "--out", str(full)]) == 0
        # killed at step 250: after the episode-end checkpoint at 200, mid-episode and
        # mid-epoch
        argv = [*FLAGS, "--steps", "300", "--out", str(killed)]
        proc = subprocess.run([sys.executable, "-c", KILL_AT, "250", *argv], check=False)
        assert proc.returncode == -signal.SIGKILL
        assert json.loads((killed / "summary.json").read_text())["env_steps"] == 200
        assert [r["epoch"] for r in _rows(killed)] == [0, 1]
        assert cli_main(["--resume", str(killed), "--no-progress"]) == 0

        rows, reference = _rows(killed), _rows(full)
        assert [r["epoch"] for r in rows] == [0, 1, 2]  # each epoch once
        assert [r["return"] for r in rows] == [r["return"] for r in reference]
        resumed, uninterrupted = MBPO.load(killed), MBPO.load(full / "agent.zip")
        assert resumed.history == rows and resumed.num_timesteps == 300
        a, b = _params(resumed), _params(uninterrupted)
        assert a.keys() == b.keys()
        assert all(torch.equal(a[k], b[k]) for k in a)  # bitwise, on CPU
        assert np.array_equal(
            resumed.replay_buffer.observations, uninterrupted.replay_buffer.observations
        )

    def test_resume_from_a_mid_episode_checkpoint(self, tmp_path: Path) -> None:
        # the checkpoint at 100 falls mid-episode: the interrupted episode restarts from a
        # reset, everything else continues (rows, counters, the real data)
        run = tmp_path / "run"
        agent = MBPO("MlpPolicy", "Pendulum-v1", seed=0, out_dir=run, **SMALL).learn(100)
        saved_obs = agent.replay_buffer.observations[:100].copy()
        resumed = MBPO.load(run)
        assert resumed.num_timesteps == 100 and resumed.replay_buffer.size() == 100
        assert np.array_equal(resumed.replay_buffer.observations[:100], saved_obs)
        assert resumed.model_pool.size() == agent.model_pool.size()
        resumed.learn(100)
        assert [r["epoch"] for r in _rows(run)] == [0, 1] and resumed.num_timesteps == 200
        assert resumed.replay_buffer.size() == 200


class TestRunDirectoryGuard:
    def test_a_fresh_agent_never_silently_replaces_a_run(self, tmp_path: Path) -> None:
        import zipfile

        from torchrl_mbrl.runs.guard import RunDirectoryExistsError

        run = tmp_path / "run"
        config = MBPOConfig().replace(**SMALL_CONFIG)
        MBPO("MlpPolicy", "Pendulum-v1", seed=0, out_dir=run, **SMALL).learn(100)
        files = {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()}
        assert "agent.zip" in files and "progress.json" in files
        with pytest.raises(RunDirectoryExistsError, match="overwrite=True"):
            MBPO("MlpPolicy", "Pendulum-v1", seed=1, out_dir=run, **SMALL)
        with pytest.raises(RunDirectoryExistsError):
            MBPO.from_config("Pendulum-v1", config, seed=1, out_dir=run)
        assert {p.name: p.read_bytes() for p in run.iterdir() if p.is_file()} == files
        # resuming the run is no fresh run: not refused
        resumed = MBPO.load(run)
        assert resumed.num_timesteps == 100 and len(resumed.history) == 1
        # overwrite=True replaces it; the flag is no attribute SB3 would save
        fresh = MBPO.from_config("Pendulum-v1", config, seed=1, out_dir=run, overwrite=True)
        assert not (run / "agent.zip").exists() and not (run / "summary.json").exists()
        assert json.loads((run / "progress.json").read_text()) == []
        assert json.loads((run / "config.json").read_text()) == fresh.config.to_dict()
        assert fresh.config.policy == "MlpPolicy" and fresh.seed == 1 and fresh.history == []
        assert "overwrite" not in vars(fresh)
        fresh.save(tmp_path / "a.zip")
        with zipfile.ZipFile(tmp_path / "a.zip") as archive:
            assert "overwrite" not in json.loads(archive.read("data").decode())


    def test_the_registry_builds_through_from_config(self) -> None:
        from torchrl_mbrl import registry

        for name, model_based in (("mbpo", True), ("sac", False)):
            algo = registry.get(name)
            config = algo.make_config("Pendulum-v1", SMALL_CONFIG)
            agent = algo.build("Pendulum-v1", config, seed=3)
            assert isinstance(agent, MBPO) and agent.config == config and agent.seed == 3
            assert agent.config.model_based is model_based and agent.out_dir is None


class TestConfig:
    def test_python_and_cli_build_the_same_agent_for_a_preset(self, tmp_path: Path) -> None:
        # InvertedPendulum-v5's preset (paper config): Python and the CLI read it alike
        agent = MBPO("MlpPolicy", "InvertedPendulum-v5")
        assert agent.config == MBPOConfig.preset("InvertedPendulum-v5")
        assert agent.config.epoch_length == 250
        assert (agent.gradient_steps, agent.target_entropy) == (10, -0.05)
        assert agent.config.rollout_schedule == (1,) and agent.rollout_length == 1
        assert not agent.config.small_data_scaling
        assert agent.dynamics_model.ensemble.num_members == 7
        run = tmp_path / "ip"
        assert cli_main(["--env", "InvertedPendulum-v5", "--steps", "0", "--out", str(run)]) == 0
        saved = json.loads((run / "config.json").read_text())
        assert saved == agent.config.replace(steps=0).to_dict()

    def test_defaults_live_in_the_config(self) -> None:
        agent = MBPO("MlpPolicy", "Pendulum-v1", learning_starts=5)
        cfg = MBPOConfig()
        assert agent.config == cfg.replace(learning_starts=5)
        assert (agent.gradient_steps, agent.batch_size, agent.buffer_size) == (
            cfg.sac.gradient_steps, cfg.sac.batch_size, cfg.sac.buffer_size,
        )
        assert agent.config.rollout_schedule == cfg.rollout_schedule == (20, 150, 1, 15)

    def test_unknown_override_names_the_closest_option(self) -> None:
        with pytest.raises(TypeError, match="did you mean 'rollout_batch_size'"):
            MBPO("MlpPolicy", "Pendulum-v1", rollout_batch_sise=10)

    def test_ensemble_kwargs_is_a_deprecated_alias(self) -> None:
        with pytest.warns(DeprecationWarning, match="ensemble_kwargs"):
            agent = MBPO(
                "MlpPolicy", "Pendulum-v1", num_members=3, num_elites=2,
                ensemble_kwargs=dict(hidden_sizes=(8,), trainer_kwargs=dict(max_epochs=4)),
            )  # fmt: skip
        assert agent.config.model.hidden_sizes == (8,) and agent.config.model.num_members == 3
        assert agent.dynamics_model.trainer.max_epochs == 4

    def test_her_preset_needs_multi_input_policy(self) -> None:
        with pytest.raises(ValueError, match="MultiInputPolicy"):
            MBPO("MlpPolicy", "FetchReach-v4")

    def test_streams_are_independent_and_seeded(self) -> None:
        seeds = stream_seeds(0)
        assert list(seeds) == list(STREAMS) and len(set(seeds.values())) == len(STREAMS)
        agent = MBPO("MlpPolicy", "Pendulum-v1", seed=0, **SMALL)
        assert agent.dynamics_model.seed == seeds["dynamics"]
        fresh = torch.Generator().manual_seed(seeds["rollout"])
        assert torch.equal(agent._rollout_generator.get_state(), fresh.get_state())


class TestHistory:
    def test_rows_per_epoch_learn_returns_self_and_the_budget(self) -> None:
        agent = MBPO("MlpPolicy", "Pendulum-v1", seed=0, steps=200, **SMALL)
        assert agent.learn() is agent and agent.num_timesteps == 200  # config.steps
        assert [r["epoch"] for r in agent.history] == [0, 1]
        for key in ("env_steps", "return", "wall_time_s", "cpu_time_s", "model/holdout_nll"):
            assert key in agent.history[-1], key
        assert agent.learn() is agent and agent.num_timesteps == 200  # nothing left

    def test_sac_baseline_has_no_model_fits(self, tmp_path: Path) -> None:
        run = tmp_path / "sac"
        assert cli_main([*FLAGS, "--algo", "sac", "--steps", "200", "--out", str(run)]) == 0
        agent = MBPO.load(run)
        assert not agent.config.model_based and agent._num_model_fits == 0
        assert [r["epoch"] for r in _rows(run)] == [0, 1]


def test_sb3_mbrl_imports_only_the_ground_floor() -> None:
    # `import sb3_mbrl` must not pull in torchrl/tensordict: MBPO's modules import only these
    # torchrl_mbrl modules (never the torchrl env layer), each by its own module path
    import ast

    allowed = {
        "torchrl_mbrl._common.nonfinite", "torchrl_mbrl._common.config",
        "torchrl_mbrl.runs.run_dir", "torchrl_mbrl._common.serialization",
        "torchrl_mbrl.models.config", "torchrl_mbrl.models.dynamics",
        "torchrl_mbrl.models.termination", "torchrl_mbrl.envs.tasks",
        "torchrl_mbrl.envs.wrappers", "torchrl_mbrl.diagnostics.lenses",
        "torchrl_mbrl.diagnostics.probes", "torchrl_mbrl._common.plain",
        "torchrl_mbrl.data.pool", "torchrl_mbrl.models.branches",
    }  # fmt: skip
    root = Path(__file__).resolve().parents[2] / "sb3_mbrl"
    found = set()
    for path in root.rglob("*.py"):
        tree = ast.parse(path.read_text())
        # an import inside a function runs only when it is called (e.g. SACStateValue's
        # tensordict module): only module-level imports load with `import sb3_mbrl`
        lazy = {
            id(n) for f in ast.walk(tree) if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef))
            for n in ast.walk(f)
        }
        for node in ast.walk(tree):
            if id(node) in lazy:
                continue
            if isinstance(node, ast.ImportFrom) and node.module:
                found.add(node.module)
            elif isinstance(node, ast.Import):
                found.update(alias.name for alias in node.names)
    ours = {m for m in found if m.split(".")[0] in ("torchrl_mbrl", "torchrl", "tensordict")}
    assert ours <= allowed, sorted(ours - allowed)
