"""Tests for the PETS loop (torchrl_mbrl.pets.PETS) and the planner as a torchrl policy."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper, InitTracker, TransformedEnv

from torchrl_mbrl.envs import get_task, make_env
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets import PETS
from torchrl_mbrl.planners import PETSPlanner

TINY = dict(
    num_members=3, num_elites=3, hidden_sizes=(32,), planning_horizon=5, optim_steps=2,
    num_candidates=16, top_k=4, num_particles=2, progress=False,
    trainer_kwargs={"max_epochs": 5, "min_steps": 0},
)


def planner_for(env_id: str, seed: int = 0) -> PETSPlanner:
    task = get_task(env_id)
    model = DynamicsModel(task.obs_dim, task.action_dim, task=task, num_members=2,
                          num_elites=2, hidden_sizes=(16,), seed=seed)
    space = make_env(env_id).action_space
    menv = ModelEnv(model, task, action_low=torch.as_tensor(space.low),
                    action_high=torch.as_tensor(space.high), seed=seed)
    return PETSPlanner(menv, planning_horizon=4, optim_steps=2, num_candidates=12, top_k=3,
                       num_particles=2, seed=seed)


class TestPlannerAsPolicy:
    # Pendulum-v1 observes float32, InvertedPendulum-v5 float64 (both act in float32).
    @pytest.mark.parametrize("env_id", ["Pendulum-v1", "InvertedPendulum-v5"])
    def test_gym_wrapper_rollout(self, env_id):
        env = GymWrapper(make_env(env_id, seed=0))
        planner = planner_for(env_id)
        td = env.rollout(6, planner)
        action = td["action"]
        low, high = env.action_spec.space.low, env.action_spec.space.high
        assert action.dtype == env.action_spec.dtype and torch.isfinite(action).all()
        assert ((action >= low) & (action <= high)).all()
        assert td["next", "observation"].dtype == env.observation_spec["observation"].dtype

    def test_collector_with_init_tracker(self):
        env = TransformedEnv(GymWrapper(make_env("InvertedPendulum-v5", seed=0)), InitTracker())
        planner = planner_for("InvertedPendulum-v5")
        resets = []
        orig = planner._initial_mean

        def spy(td, batch):
            out = orig(td, batch)
            resets.append(bool(td["is_init"].any()))
            return out

        planner._initial_mean = spy
        collector = Collector(env, planner, frames_per_batch=10, total_frames=20)
        frames = 0
        for batch in collector:
            assert batch["action"].shape == (10, 1) and torch.isfinite(batch["action"]).all()
            frames += batch.numel()
        collector.shutdown()
        assert frames == 20
        # the untrained model drops the pole within a few steps: episode starts are flagged
        assert resets[0] and sum(resets) >= 2


class TestPETS:
    def test_rows_run_directory_and_success_column(self, tmp_path):
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=8, out_dir=tmp_path,
                     **TINY)
        rows = agent.learn(2)
        assert [r["episode"] for r in rows] == [0, 1, 2]
        assert rows[0]["random"] and not rows[1]["random"]
        assert [r["env_steps"] for r in rows] == [8, 16, 24]
        for key in ("return", "success", "holdout_nll", "calibration_error", "coverage_90"):
            assert key in rows[1], key
        assert rows[1]["plan_ms"] > 0 and isinstance(rows[1]["success"], bool)
        for name in ("progress.csv", "progress.json", "learning_curve.png", "config.json"):
            assert (tmp_path / name).exists(), name
        header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
        assert {"episode", "return", "env_steps", "plan_ms", "holdout_nll"} <= set(header)

    def test_retrain_cadence(self):
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=4, retrain_every=2,
                     retrain_every_steps=None, **TINY)
        rows = agent.learn(4)
        fitted = ["holdout_nll" in r for r in rows]
        assert fitted == [True, False, True, False, True]
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=6,
                     retrain_every_steps=3, **TINY)
        rows = agent.learn(1)
        assert rows[1]["mid_episode_fits"] == 2

    def test_seeded_runs_are_identical(self):
        runs = []
        for _ in range(2):
            agent = PETS("Pendulum-v1", seed=3, max_episode_steps=6, **TINY)
            runs.append([r["return"] for r in agent.learn(1)])
        assert runs[0] == runs[1]

    def test_save_load_round_trip(self, tmp_path):
        agent = PETS("Pendulum-v1", seed=1, max_episode_steps=6, objective="cvar", **TINY)
        agent.learn(1)
        path = agent.save(tmp_path / "pets.pt")
        loaded = PETS.load(path, progress=False)
        assert loaded.planner.settings() == agent.planner.settings()
        assert loaded.env_steps == agent.env_steps and loaded.fitted
        obs, act, _ = agent.dataset()
        torch.testing.assert_close(loaded.dataset()[0], obs)
        a = agent.model.predict(obs[:5], act[:5]).next_obs_mean
        b = loaded.model.predict(obs[:5], act[:5]).next_obs_mean
        torch.testing.assert_close(a, b)
        rows = loaded.learn(1)  # keeps learning without a random phase
        assert not rows[0]["random"] and rows[0]["episode"] == agent.episodes_done

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="bounded continuous"):
            PETS(gym.make("CartPole-v1"), seed=0, task=get_task("InvertedPendulum-v5"), **TINY)
        with pytest.raises(TypeError, match="env must be"):
            PETS(42, **TINY)
        with pytest.raises(ValueError, match="initial_episodes"):
            PETS("Pendulum-v1", initial_episodes=0, **TINY)

    @pytest.mark.slow
    def test_learns_inverted_pendulum_far_better_than_random(self):
        env = make_env("InvertedPendulum-v5", seed=123)
        rng = np.random.default_rng(0)
        random_returns = []
        for _ in range(10):
            env.reset()
            total, done = 0.0, False
            while not done:
                _, r, term, trunc, _ = env.step(rng.uniform(-3, 3, size=1))
                total += r
                done = term or trunc
            random_returns.append(total)
        random_mean = float(np.mean(random_returns))
        agent = PETS(
            "InvertedPendulum-v5", seed=0, num_members=3, num_elites=3, hidden_sizes=(64, 64),
            planning_horizon=15, optim_steps=3, num_candidates=60, top_k=6, num_particles=4,
            initial_steps=100, max_episode_steps=100, progress=False,
            trainer_kwargs={"max_epochs": 100},
        )
        threads = torch.get_num_threads()
        torch.set_num_threads(1)  # the measured numbers below; also no OpenMP spin on busy CI
        try:
            rows = agent.learn(3)
        finally:
            torch.set_num_threads(threads)
        planned = [r["return"] for r in rows if not r["random"]]
        assert random_mean < 10.0
        # measured: random 5.3, planned [27, 55, 91] (100-step cap)
        assert max(planned) >= 8 * random_mean, (planned, random_mean)
