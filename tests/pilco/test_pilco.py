"""The PILCO trainer: learning on the Pendulum swing-up, config, run directory, save/load, resume
after a SIGKILL, seed streams, CLI, errors."""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_mbrl._common.config import spawn_seeds
from torchrl_mbrl.pilco import PILCO, GPDynamics, LinearController, RBFController, get_setup
from torchrl_mbrl.pilco.trainer import SEED_STREAMS, PILCOConfig, cli_main
from torchrl_mbrl.runs.guard import holds_run

# Tiny budgets: these tests check plumbing, not learning.
TINY = {"num_basis": 5, "opt_iters": 2, "progress": False, "gp_kwargs": {"fit_iters": 10}}


class TestPILCOLearning:
    def test_pendulum_swingup_beats_random(self, device: torch.device) -> None:
        if device.type != "cpu":
            pytest.skip("the learning run is timed for CPU; other devices run the small tests")
        # Random actions over the 4 s swing-up return -695 on average, -626 at best (30
        # episodes). With the single-seed streams before issue 12 this run's policies improved
        # every trial, to about -430 at trial 4; it passes on the spawn_seeds streams too.
        agent = PILCO("Pendulum-v1", seed=0, num_basis=20, opt_iters=25, progress=False)
        rows = agent.learn(4).history
        best = max(r["return"] for r in rows[1:])
        assert rows[0]["return"] < -550  # the random rollout
        assert best > -500, [round(r["return"], 1) for r in rows]
        # The model predicts the policy's cost: the realised cost of the best trial is within
        # the predicted band widened by 30 % of the horizon.
        last = max(rows[1:], key=lambda r: r["return"])
        gap = last["predicted_cost"] - last["realised_cost"]
        assert abs(gap) < 0.3 * agent.horizon, [(r.get("predicted_cost"), r["realised_cost"])
                                                 for r in rows]


class TestPILCORun:
    def test_run_dir_rows_and_save_load_round_trip(self, tmp_path, device: torch.device) -> None:
        agent = PILCO("Pendulum-v1", seed=1, out_dir=tmp_path / "run", device=device, **TINY)
        rows = agent.learn(1).history
        assert [r["trial"] for r in rows] == [0, 1]
        for key in ("return", "success", "predicted_cost", "predicted_cost_low",
                    "predicted_cost_high", "realised_cost", "gp_neg_mll", "gp_test_rmse_ratio",
                    "fit_seconds", "opt_seconds", "wall_time_s", "env_steps"):
            assert key in rows[1], key
        assert rows[1]["env_steps"] == 80 and rows[1]["gp_points"] == 40
        assert rows[1]["predicted_cost_low"] <= rows[1]["predicted_cost"]
        run = tmp_path / "run"
        for name in ("config.json", "progress.csv", "progress.json", "learning_curve.png",
                     "agent.pt", "summary.json"):
            assert (run / name).exists(), name
        assert json.loads((run / "progress.json").read_text())[1]["trial"] == 1

        assert json.loads((run / "config.json").read_text()) == agent.config.to_dict()
        summary = json.loads((run / "summary.json").read_text())
        assert summary["trials"] == 1 and summary["env_steps"] == 80
        loaded = PILCO.load(run / "agent.pt", device=device)
        assert loaded.out_dir is None  # a file: no run directory unless out_dir= is given
        x = torch.randn(7, agent.ctrl_in, dtype=torch.float64, device=device)
        q = torch.randn(7, agent.gp.input_dim, dtype=torch.float64, device=device)
        with torch.no_grad():
            torch.testing.assert_close(loaded.controller(x), agent.controller(x))
            torch.testing.assert_close(loaded.gp.predict(q), agent.gp.predict(q))
            torch.testing.assert_close(loaded.expected_cost(), agent.expected_cost())
        assert loaded.history == agent.history and loaded.trial == 1 and loaded.env_steps == 80
        assert loaded.config == agent.config and len(loaded.inputs) == 2
        loaded.learn(1)  # carries on from the saved data
        assert loaded.history[-1]["trial"] == 2 and loaded.history[-1]["gp_points"] == 80

    def test_same_seed_same_run(self) -> None:
        a = PILCO("Pendulum-v1", seed=3, **TINY).learn(1).history
        b = PILCO("Pendulum-v1", seed=3, **TINY).learn(1).history
        keys = ("return", "predicted_cost", "realised_cost")
        assert [[r.get(k) for k in keys] for r in a] == [[r.get(k) for k in keys] for r in b]

    def test_transitions_are_augmented_inputs_and_wrapped_increments(self) -> None:
        agent = PILCO("Pendulum-v1", seed=0, **TINY)
        states = np.array([[math.pi - 0.05, 1.0], [-math.pi + 0.05, 1.2]])  # crosses +-pi
        ep = {"states": states, "actions": np.array([[0.5]])}
        x, y = agent._transitions(ep)
        np.testing.assert_allclose(
            x[0], [1.0, math.sin(math.pi - 0.05), math.cos(math.pi - 0.05), 0.5]
        )
        np.testing.assert_allclose(y[0], [0.1, 0.2], atol=1e-12)

    def test_cartpole_setup_matches_env_reward(self) -> None:
        setup = get_setup("mbrl/CartPoleSwingUp-v0")
        env = setup.make(0)
        obs, _ = env.reset()
        obs, reward, *_ = env.step(np.array([3.0], dtype=np.float32))
        state = setup.state(obs)
        z = np.concatenate([state, np.sin(state[[2]]), np.cos(state[[2]])])
        cost = setup.cost(torch.as_tensor(z)[None])
        assert float(1.0 - cost) == pytest.approx(reward, rel=1e-9)

    def test_linear_controller_option(self) -> None:
        agent = PILCO("mbrl/CartPoleSwingUp-v0", seed=0, controller="linear", opt_iters=2,
                      progress=False, gp_kwargs={"fit_iters": 10})
        assert type(agent.controller) is LinearController  # not the default RBF network
        assert agent.config.controller == "linear"
        rows = agent.learn(1).history
        assert rows[-1]["trial"] == 1 and math.isfinite(rows[-1]["predicted_cost"])
        assert isinstance(agent.gp, GPDynamics)
        assert type(agent.controller) is LinearController  # the policy search kept it

    def test_adam_optimizer_lowers_the_expected_cost(self) -> None:
        # Same random rollout and GP as the L-BFGS default; 15 Adam steps at the default
        # learning rate take J from 39.97 to about 39.13 (with 0 steps it stays 39.97).
        agent = PILCO("Pendulum-v1", seed=2, optimizer="adam", opt_iters=15, num_basis=5,
                      progress=False, gp_kwargs={"fit_iters": 10})
        row = agent.learn(1).history[-1]
        assert row["predicted_cost"] < row["initial_cost"] - 0.5, row
        assert agent.config.optimizer == "adam"


class TestPILCOErrors:
    def test_discrete_actions_fail_early(self) -> None:
        setup = get_setup("Pendulum-v1")
        with pytest.raises(ValueError, match="Box action space"):
            PILCO(gym.make("CartPole-v1"), setup=setup, progress=False)

    def test_unknown_env_names_the_fix(self) -> None:
        with pytest.raises(KeyError, match="PILCOSetup"):
            PILCO("HalfCheetah-v5", progress=False)

    def test_bad_options(self) -> None:
        with pytest.raises(ValueError, match="optimizer"):
            PILCO("Pendulum-v1", optimizer="sgd", progress=False)
        with pytest.raises(ValueError, match="controller"):
            PILCO("Pendulum-v1", controller="mlp", progress=False)

    def test_unknown_override_names_the_closest_option(self) -> None:
        with pytest.raises(TypeError, match="did you mean 'num_basis'"):
            PILCO("Pendulum-v1", num_basi=5)

    def test_custom_controller_instance_saves_by_class_name(self, tmp_path) -> None:
        ctrl = RBFController(3, 1, num_basis=4, max_action=2.0, seed=0)
        agent = PILCO("Pendulum-v1", controller=ctrl, opt_iters=1, progress=False,
                      out_dir=tmp_path / "run", gp_kwargs={"fit_iters": 5})
        assert agent.controller is ctrl and agent.config.controller == "RBFController"
        agent.learn(1)
        assert json.loads((tmp_path / "run" / "config.json").read_text())["controller"] == (
            "RBFController")
        with pytest.raises(ValueError, match="custom controller"):
            PILCO.load(tmp_path / "run")
        other = RBFController(3, 1, num_basis=4, max_action=2.0, seed=1)
        loaded = PILCO.load(tmp_path / "run", controller=other)
        assert loaded.controller is other and loaded.config.controller == "RBFController"
        for name, value in ctrl.state_dict().items():
            assert torch.equal(other.state_dict()[name], value), name


class TestPILCOConfig:
    def test_bare_constructor_uses_the_preset_and_the_cli_builds_the_same(self, tmp_path) -> None:
        assert PILCO("mbrl/CartPoleSwingUp-v0").config == PILCOConfig.preset(
            "mbrl/CartPoleSwingUp-v0")
        assert PILCOConfig.preset("mbrl/CartPoleSwingUp-v0").opt_iters == 50 != (
            PILCOConfig().opt_iters)
        assert PILCO("Pendulum-v1", seed=0, num_basis=7).config == PILCOConfig.preset(
            "Pendulum-v1").replace(num_basis=7)
        out = tmp_path / "cli"
        # trials 0 is refused after the config is resolved, before anything runs: the
        # run-directory guard has claimed (created) --out by then, but no run is in it
        with pytest.raises(SystemExit):
            cli_main(["--env", "Pendulum-v1", "--trials", "0", "--threads", "0", "--out",
                      str(out)])
        assert not holds_run(out)

    def test_history_keys_and_deprecated_rows_alias(self) -> None:
        agent = PILCO("Pendulum-v1", seed=2, **TINY)
        assert agent.learn(0) is agent and agent.budget_done == 0
        row = agent.history[0]
        for key in ("trial", "env_steps", "return", "wall_time_s", "cpu_time_s"):
            assert key in row, key
        with pytest.warns(DeprecationWarning, match="history"):
            assert agent.rows is agent.history

    def test_every_stream_has_its_own_seed(self) -> None:
        # One seed used to seed the env, the random actions, the controller and the GP alike.
        agent = PILCO("Pendulum-v1", seed=4, **TINY)
        seeds = spawn_seeds(4, SEED_STREAMS)
        assert agent._seeds == seeds and len(set(seeds.values())) == len(SEED_STREAMS)
        assert agent.gp.seed == seeds["gp"]
        first = agent.rollout(random=True)
        env = get_setup("Pendulum-v1").make(None)
        obs, _ = env.reset(seed=seeds["env"])
        np.testing.assert_array_equal(first["states"][0], agent.setup.state(obs))
        rng = np.random.default_rng(seeds["random_actions"])
        low, high = env.action_space.low, env.action_space.high
        np.testing.assert_allclose(first["actions"][0], rng.uniform(low, high).astype(np.float32))

    def test_stop_on_success_keeps_a_finished_run_finished(self) -> None:
        agent = PILCO("Pendulum-v1", seed=0, stop_on_success=True, **TINY)
        agent.learn(0)
        agent.history.append({"trial": 1, "success": True, "policy": "pilco"})  # as if solved
        agent.learn(3)
        assert agent.trial == 0 and len(agent.history) == 2


# A tiny run whose every random stream matters: sparse GP from trial 1 (subset and pseudo-input
# draws), one perturbed restart per trial, the env's reset noise, the random actions.
KILL_FLAGS = ["--env", "Pendulum-v1", "--seed", "5", "--trials", "2", "--num-basis", "5",
              "--opt-iters", "2", "--opt-restarts", "1", "--horizon", "10",
              "--max-inducing", "30", "--no-progress", "--threads", "1"]
TIMING = ("wall_time_s", "cpu_time_s", "fit_seconds", "opt_seconds")


def _untimed(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


def _cli_in_process(argv: list[str]) -> int:
    from torchrl_mbrl.cli import main

    threads = torch.get_num_threads()
    try:
        return main(["train", "pilco", *argv])
    finally:
        torch.set_num_threads(threads)


class TestPILCOResume:
    def test_sigkill_mid_trial_then_resume_is_the_uninterrupted_run(self, tmp_path) -> None:
        root = Path(__file__).resolve().parents[2]
        run = tmp_path / "killed"
        env = {**os.environ, "PYTHONPATH": str(root)}
        proc = subprocess.Popen(
            [sys.executable, "-m", "torchrl_mbrl.cli", "train", "pilco", *KILL_FLAGS, "--out",
             str(run)], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
        )
        try:
            deadline = time.monotonic() + 240
            while time.monotonic() < deadline and proc.poll() is None:
                summary = run / "summary.json"
                if summary.exists() and json.loads(summary.read_text())["trials"] >= 1:
                    break
                time.sleep(0.05)
            time.sleep(0.5)  # into trial 2 (a trial takes seconds here)
            assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
            proc.send_signal(signal.SIGKILL)
            proc.wait(timeout=30)
        finally:
            if proc.poll() is None:
                proc.kill()
        saved = torch.load(run / "agent.pt", weights_only=True)
        done = saved["trial"]  # the last checkpoint before the kill
        assert done >= 1 and json.loads((run / "summary.json").read_text())["trials"] == done

        assert _cli_in_process(["--resume", str(run), "--threads", "1"]) == 0
        resumed = PILCO.load(run)
        assert _cli_in_process([*KILL_FLAGS, "--out", str(tmp_path / "whole")]) == 0
        whole = PILCO.load(tmp_path / "whole")

        rows = json.loads((run / "progress.json").read_text())
        with (run / "progress.csv").open() as f:
            csv_trials = [int(r["trial"]) for r in csv.DictReader(f)]
        assert [r["trial"] for r in rows] == csv_trials == [0, 1, 2]  # each once
        assert rows == resumed.history
        assert _untimed(resumed.history) == _untimed(whole.history)
        for name, value in whole.controller.state_dict().items():
            assert torch.equal(resumed.controller.state_dict()[name], value), name
        for name, value in whole.gp.get_state().items():
            assert (value is None) == (resumed.gp.get_state()[name] is None), name
            if value is not None:
                assert torch.equal(resumed.gp.get_state()[name], value), name
        assert _same_rng(resumed, whole)  # env, action space, random actions, GP, restarts

    def test_load_of_a_run_dir_keeps_writing_there(self, tmp_path) -> None:
        run = tmp_path / "run"
        PILCO("Pendulum-v1", seed=1, out_dir=run, **TINY).learn(0)
        (run / "progress.json").write_text("[]")  # a crash after the checkpoint is rewritten
        agent = PILCO.load(run, progress=False)
        assert agent.out_dir == run and [r["trial"] for r in agent.history] == [0]
        agent.learn(1)
        assert [r["trial"] for r in json.loads((run / "progress.json").read_text())] == [0, 1]
        assert PILCO.load(run).trial == 1


def _same_rng(a: PILCO, b: PILCO) -> bool:
    sa, sb = a._rng_state(), b._rng_state()
    return all(
        torch.equal(sa[k], sb[k]) if isinstance(sa[k], torch.Tensor) else sa[k] == sb[k]
        for k in sa
    )


def test_cli_writes_a_run_directory(tmp_path, capsys) -> None:
    from torchrl_mbrl.cli import main

    argv = ["--env", "Pendulum-v1", "--trials", "1", "--seed", "0", "--opt-iters", "1",
            "--num-basis", "5", "--out", str(tmp_path / "cli"), "--no-progress",
            "--threads", "0"]
    assert main(["train", "pilco", *argv]) == 0  # the `mbrl` console script dispatches here
    for name in ("config.json", "progress.csv", "progress.json", "learning_curve.png",
                 "summary.json", "agent.pt"):
        assert (tmp_path / "cli" / name).exists(), name
    assert json.loads((tmp_path / "cli" / "config.json").read_text()) == PILCOConfig.preset(
        "Pendulum-v1").replace(trials=1, opt_iters=1, num_basis=5, progress=False).to_dict()
    assert "predicted_cost" in capsys.readouterr().out
