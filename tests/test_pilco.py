"""The PILCO trainer: learning on the Pendulum swing-up, run directory, save/load, CLI, errors."""

from __future__ import annotations

import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

from torchrl_mbrl.pilco import PILCO, GPDynamics, RBFController, get_setup
from torchrl_mbrl.pilco.cli import cli_main

# Tiny budgets: these tests check plumbing, not learning.
TINY = {"num_basis": 5, "opt_iters": 2, "progress": False, "gp_kwargs": {"fit_iters": 10}}


class TestPILCOLearning:
    def test_pendulum_swingup_beats_random(self, device: torch.device) -> None:
        if device.type != "cpu":
            pytest.skip("the learning run is timed for CPU; other devices run the small tests")
        # Random actions over the 4 s swing-up return -695 on average, -626 at best (30
        # episodes); this run's policies improve every trial, to about -430 at trial 4.
        agent = PILCO("Pendulum-v1", seed=0, num_basis=20, opt_iters=25, progress=False)
        rows = agent.learn(4)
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
        rows = agent.learn(1)
        assert [r["trial"] for r in rows] == [0, 1]
        for key in ("return", "success", "predicted_cost", "predicted_cost_low",
                    "predicted_cost_high", "realised_cost", "gp_neg_mll", "gp_test_rmse_ratio",
                    "fit_seconds", "opt_seconds", "wall_time_s", "env_steps"):
            assert key in rows[1], key
        assert rows[1]["env_steps"] == 80 and rows[1]["gp_points"] == 40
        assert rows[1]["predicted_cost_low"] <= rows[1]["predicted_cost"]
        run = tmp_path / "run"
        for name in ("config.json", "progress.csv", "progress.json", "learning_curve.png",
                     "pilco.pt"):
            assert (run / name).exists(), name
        assert json.loads((run / "progress.json").read_text())[1]["trial"] == 1

        loaded = PILCO.load(run / "pilco.pt", device=device)
        x = torch.randn(7, agent.ctrl_in, dtype=torch.float64, device=device)
        q = torch.randn(7, agent.gp.input_dim, dtype=torch.float64, device=device)
        with torch.no_grad():
            torch.testing.assert_close(loaded.controller(x), agent.controller(x))
            torch.testing.assert_close(loaded.gp.predict(q), agent.gp.predict(q))
            torch.testing.assert_close(loaded.expected_cost(), agent.expected_cost())
        assert loaded.rows == agent.rows and loaded.trial == 1 and loaded.env_steps == 80
        assert len(loaded.inputs) == 2
        loaded.learn(1)  # carries on from the saved data
        assert loaded.rows[-1]["trial"] == 2 and loaded.rows[-1]["gp_points"] == 80

    def test_same_seed_same_run(self) -> None:
        a = PILCO("Pendulum-v1", seed=3, **TINY).learn(1)
        b = PILCO("Pendulum-v1", seed=3, **TINY).learn(1)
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
        rows = agent.learn(1)
        assert rows[-1]["trial"] == 1 and math.isfinite(rows[-1]["predicted_cost"])
        assert isinstance(agent.gp, GPDynamics)

    def test_adam_optimizer_lowers_the_expected_cost(self) -> None:
        # Same random rollout and GP as the L-BFGS default; 15 Adam steps at the default
        # learning rate take J from 39.84 to about 38.9 (with 0 steps it stays 39.84).
        agent = PILCO("Pendulum-v1", seed=0, optimizer="adam", opt_iters=15, num_basis=5,
                      progress=False, gp_kwargs={"fit_iters": 10})
        row = agent.learn(1)[-1]
        assert row["predicted_cost"] < row["initial_cost"] - 0.5, row
        assert agent.config["optimizer"] == "adam"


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

    def test_custom_controller_instance(self) -> None:
        ctrl = RBFController(3, 1, num_basis=4, max_action=2.0, seed=0)
        agent = PILCO("Pendulum-v1", controller=ctrl, opt_iters=1, progress=False)
        assert agent.controller is ctrl


def test_cli_writes_a_run_directory(tmp_path, capsys) -> None:
    from torchrl_mbrl.cli import main

    argv = ["--env", "Pendulum-v1", "--trials", "1", "--seed", "0", "--opt-iters", "1",
            "--num-basis", "5", "--out", str(tmp_path / "cli"), "--no-progress"]
    assert main(["train", "pilco", *argv]) == 0  # the `mbrl` console script dispatches here
    assert (tmp_path / "cli" / "progress.csv").exists()
    assert "predicted_cost" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli_main(["--trials", "0"])
