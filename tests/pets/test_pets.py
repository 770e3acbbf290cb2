"""Tests for the PETS loop (torchrl_mbrl.pets.PETS) and the planner as a torchrl policy."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper, InitTracker, TransformedEnv

from torchrl_mbrl import cli
from torchrl_mbrl._common.config import spawn_seeds
from torchrl_mbrl.envs import get_task, make_env
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets import PETS, SEED_STREAMS, PETSConfig
from torchrl_mbrl.planners import PETSPlanner, PlannerConfig

TINY = dict(
    num_members=3, num_elites=3, hidden_sizes=(32,), planning_horizon=5, optim_steps=2,
    num_candidates=16, top_k=4, num_particles=2, progress=False,
    max_epochs=5, trainer_kwargs={"min_steps": 0},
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
    def test_construction_leaves_the_env_untouched(self):
        # PETS reads the success flag from the first real step: building it neither resets
        # nor steps the user's env, nor draws from its generators
        env = gym.make("InvertedPendulum-v5")
        env.reset(seed=3)
        for _ in range(3):
            env.step(np.full(1, 0.5, dtype=np.float32))
        sim = env.unwrapped
        qpos, qvel = sim.data.qpos.copy(), sim.data.qvel.copy()
        rng = sim.np_random.bit_generator.state
        space_rng = env.action_space.np_random.bit_generator.state
        elapsed = env._elapsed_steps
        PETS(env, seed=0, **TINY)
        np.testing.assert_array_equal(sim.data.qpos, qpos)
        np.testing.assert_array_equal(sim.data.qvel, qvel)
        assert sim.np_random.bit_generator.state == rng
        assert env.action_space.np_random.bit_generator.state == space_rng
        assert env._elapsed_steps == elapsed

    def test_rows_run_directory_and_success_column(self, tmp_path):
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=8, out_dir=tmp_path,
                     **TINY)
        assert agent.learn(2) is agent
        rows = agent.history
        assert [r["episode"] for r in rows] == [0, 1, 2]
        assert rows[0]["random"] and not rows[1]["random"]
        assert [r["env_steps"] for r in rows] == [8, 16, 24]
        for key in ("return", "success", "holdout_nll", "calibration_error", "coverage_90",
                    "wall_time_s", "cpu_time_s"):
            assert key in rows[1], key
        assert rows[1]["plan_ms"] > 0 and isinstance(rows[1]["success"], bool)
        for name in ("progress.csv", "progress.json", "learning_curve.png", "config.json",
                     "summary.json", "agent.pt"):
            assert (tmp_path / name).exists(), name
        header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
        assert {"episode", "return", "env_steps", "plan_ms", "holdout_nll"} <= set(header)
        assert json.loads((tmp_path / "config.json").read_text()) == agent.config.to_dict()
        summary = json.loads((tmp_path / "summary.json").read_text())
        assert summary["episodes"] == 2 and summary["rows"] == 3 and summary["seed"] == 0
        with pytest.warns(DeprecationWarning, match="history"):
            assert agent.rows is agent.history

    def test_rows_without_run_dir_have_the_shared_keys(self):
        agent = PETS("Pendulum-v1", seed=0, max_episode_steps=4, **TINY).learn(1)
        for row in agent.history:
            assert {"episode", "env_steps", "return", "wall_time_s", "cpu_time_s"} <= set(row)
        assert agent.out_dir is None and agent.checkpoint_path is None

    def test_retrain_cadence(self):
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=4, retrain_every=2,
                     retrain_every_steps=None, **TINY)
        fitted = ["holdout_nll" in r for r in agent.learn(4).history]
        assert fitted == [True, False, True, False, True]
        agent = PETS("mbrl/CartPoleSwingUp-v0", seed=0, max_episode_steps=6,
                     retrain_every_steps=3, **TINY)
        assert agent.learn(1).history[1]["mid_episode_fits"] == 2

    def test_learn_without_argument_runs_the_configured_budget(self):
        agent = PETS("Pendulum-v1", seed=0, max_episode_steps=4, episodes=2, **TINY)
        assert agent.learn().budget_done == 2 and len(agent.history) == 3
        assert agent.learn().budget_done == 2  # nothing left
        assert agent.learn(1).budget_done == 3

    def test_seeded_runs_are_identical(self):
        runs = []
        for seed in (3, 3, 4):
            agent = PETS("Pendulum-v1", seed=seed, max_episode_steps=6, **TINY)
            runs.append([r["return"] for r in agent.learn(1).history])
        assert runs[0] == runs[1] and runs[0] != runs[2]

    def test_random_streams_are_independent(self):
        # Seeds used to be seed+1 (model), seed+2 (model env), ...: the model's trainer
        # (model seed + 1) and the model env then drew the same numbers.
        agent = PETS("Pendulum-v1", seed=0, **TINY)
        gens = [agent.model.generator, agent.model.trainer.generator,
                agent.model_env.generator, agent.planner.generator]
        states = [bytes(g.get_state().numpy()) for g in gens]
        assert len(set(states)) == len(states)
        seeds = spawn_seeds(0, SEED_STREAMS)
        assert agent.model.seed == seeds["model"]

    def test_constructor_and_cli_share_the_preset(self):
        agent = PETS("Pendulum-v1", seed=0)
        assert agent.config == PETSConfig.preset("Pendulum-v1")
        assert agent.planner.planning_horizon == 25 and agent.model.num_members == 5
        # an env without a preset gets the PETS paper's setting
        assert PETSConfig.for_env("Hopper-v5") == PETSConfig()
        assert PETSConfig().planner.num_candidates == 350
        assert PETSConfig().model.hidden_sizes == (200, 200, 200, 200)

    def test_presets_are_valid_configs(self):
        for name in PETSConfig.presets:
            cfg = PETSConfig.preset(name)
            assert cfg.episodes >= 1 and cfg.planner.top_k <= cfg.planner.num_candidates, name
        assert PETSConfig.preset("Reacher-v5").initial_episodes == 2
        assert PETSConfig.preset("FetchReachDense-v4").planner.num_particles == 4

    def test_planner_defaults_are_declared_once(self):
        import inspect

        from torchrl_mbrl.planners import CEMOptimizer, ICEMOptimizer

        cfg = PlannerConfig().planner_kwargs()
        del cfg["return_mode"]  # None: each optimiser's own (CEM "mean", iCEM "best")
        for fn in (PETSPlanner.__init__, CEMOptimizer.__init__, ICEMOptimizer.__init__):
            for name, param in inspect.signature(fn).parameters.items():
                if name in cfg and param.default is not inspect.Parameter.empty:
                    assert param.default == cfg[name], (fn.__qualname__, name)

    def test_save_load_round_trip(self, tmp_path):
        agent = PETS("Pendulum-v1", seed=1, max_episode_steps=6, objective="cvar", **TINY)
        agent.learn(1)
        path = agent.save(tmp_path / "pets.pt")
        loaded = PETS.load(path, progress=False)
        assert loaded.config == agent.config.replace(progress=False)
        assert loaded.planner.settings() == agent.planner.settings()
        assert loaded.env_steps == agent.env_steps and loaded.fitted
        assert loaded.out_dir is None and loaded.history == agent.history
        obs, act, _ = agent.dataset()
        torch.testing.assert_close(loaded.dataset()[0], obs)
        a = agent.model.predict(obs[:5], act[:5]).next_obs_mean
        b = loaded.model.predict(obs[:5], act[:5]).next_obs_mean
        torch.testing.assert_close(a, b)
        # the planner's random stream is restored too: the same actions
        for o in obs[:3]:
            np.testing.assert_array_equal(agent.predict(o.numpy()), loaded.predict(o.numpy()))
        rows = loaded.learn(1).history  # keeps learning without a random phase
        assert not rows[-1]["random"] and rows[-1]["episode"] == agent.episodes_done

    def test_load_of_a_run_dir_keeps_writing_there(self, tmp_path):
        run = tmp_path / "run"
        PETS("Pendulum-v1", seed=0, max_episode_steps=4, out_dir=run, **TINY).learn(1)
        loaded = PETS.load(run)
        assert loaded.out_dir == run and loaded.budget_done == 1
        loaded.learn(1)
        rows = json.loads((run / "progress.json").read_text())
        assert [r["episode"] for r in rows] == [0, 1, 2] == [r["episode"] for r in
                                                            loaded.history]
        other = PETS.load(run / "agent.pt", out_dir=tmp_path / "copy")
        assert other.out_dir == tmp_path / "copy" and (tmp_path / "copy" / "config.json").exists()

    def test_bad_inputs(self):
        with pytest.raises(ValueError, match="bounded continuous"):
            PETS(gym.make("CartPole-v1"), seed=0, task=get_task("InvertedPendulum-v5"), **TINY)
        with pytest.raises(TypeError, match="env must be"):
            PETS(42, **TINY)
        with pytest.raises(ValueError, match="initial_episodes"):
            PETS("Pendulum-v1", initial_episodes=0, **TINY)
        with pytest.raises(TypeError, match="seed is keyword-only"):
            PETS("Pendulum-v1", 0)
        with pytest.raises(TypeError, match="did you mean 'top_k'"):
            PETS("Pendulum-v1", top_kk=3)


# A run killed with SIGKILL: by its own env in the middle of an episode (after two episodes'
# checkpoints), or inside the third checkpoint's save (the row is in progress.csv, the
# checkpoint is not). The real ``mbrl train pets`` CLI runs in the subprocess.
_KILLED_RUN = textwrap.dedent(
    """
    import os, signal, sys
    import gymnasium as gym
    import torch
    torch.set_num_threads(1)
    import torchrl_mbrl.pets.loop as pets  # make_env as the trainer sees it
    from torchrl_mbrl import cli

    mode, kill_at = sys.argv[1], int(sys.argv[2])

    class KillAt(gym.Wrapper):
        count = 0

        def step(self, action):
            KillAt.count += 1
            if KillAt.count == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return self.env.step(action)

    if mode == "mid_episode":
        make_env = pets.make_env
        pets.make_env = lambda *a, **k: KillAt(make_env(*a, **k))
    else:
        save = pets.PETS.save
        calls = []

        def dying_save(self, path):
            calls.append(path)
            if len(calls) == kill_at:
                os.kill(os.getpid(), signal.SIGKILL)
            return save(self, path)

        pets.PETS.save = dying_save
    cli.main(["train", "pets", *sys.argv[3:]])
    """
)
EPISODE = 10
KILL_FLAGS = [
    "--env", "Pendulum-v1", "--seed", "5", "--episodes", "3", "--max-episode-steps",
    str(EPISODE), "--horizon", "4", "--iters", "2", "--candidates", "12",
    "--top-candidates", "3", "--particles", "2", "--ensemble-size", "3", "--elites", "2",
    "--hidden", "16", "--max-epochs", "4", "--no-progress", "--threads", "1",
]


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("ref") / "run"
    threads = torch.get_num_threads()
    try:
        assert cli.main(["train", "pets", *KILL_FLAGS, "--out", str(out)]) == 0
    finally:
        torch.set_num_threads(threads)
    return out


@pytest.mark.parametrize(
    ("mode", "kill_at"),
    # step 1 of make_env's probe + 2 episodes + 5 steps into the third; the 3rd save call
    [("mid_episode", 1 + 2 * EPISODE + 5), ("in_checkpoint", 3)],
)
def test_sigkill_then_resume_is_the_uninterrupted_run(tmp_path, uninterrupted, mode, kill_at):
    run = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    proc = subprocess.run(
        [sys.executable, "-c", _KILLED_RUN, mode, str(kill_at), *KILL_FLAGS, "--out", str(run)],
        env=env, capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == -signal.SIGKILL, proc.stderr[-2000:]
    logged = json.loads((run / "progress.json").read_text())
    assert [r["episode"] for r in logged] == ([0, 1] if mode == "mid_episode" else [0, 1, 2])
    threads = torch.get_num_threads()
    try:  # resume through the CLI, in this process
        assert cli.main(["train", "pets", "--resume", str(run), "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(threads)
    resumed, ref = PETS.load(run), PETS.load(uninterrupted)
    episodes = [r["episode"] for r in resumed.history]
    assert episodes == list(range(4))  # 1 random + 3 planned, each once
    with (run / "progress.csv").open() as f:
        csv_rows = list(csv.DictReader(f))
    assert [int(r["episode"]) for r in csv_rows] == episodes
    assert json.loads((run / "progress.json").read_text()) == resumed.history
    assert [r["return"] for r in resumed.history] == [r["return"] for r in ref.history]
    assert [float(r["return"]) for r in csv_rows] == [r["return"] for r in ref.history]
    for (name, a), b in zip(resumed.model.state_dict().items(), ref.model.state_dict().values()):
        assert torch.equal(a, b), name
    for key in ("exp_avg", "exp_avg_sq"):
        for sa, sb in zip(resumed.model.trainer.optimizer.state_dict()["state"].values(),
                          ref.model.trainer.optimizer.state_dict()["state"].values()):
            assert torch.equal(sa[key], sb[key])
    obs = resumed.dataset()[0][-1].numpy()
    np.testing.assert_array_equal(resumed.predict(obs), ref.predict(obs))


class TestLearning:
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
            rows = agent.learn(3).history
        finally:
            torch.set_num_threads(threads)
        planned = [r["return"] for r in rows if not r["random"]]
        assert random_mean < 10.0
        # measured: random 5.3, planned [56, 65, 92] (100-step cap; seed streams of issue 12;
        # [27, 55, 91] with the earlier seed+k streams)
        assert max(planned) >= 8 * random_mean, (planned, random_mean)
