"""MBPO as a drop-in SB3 SAC: training loop, branches, save/load, determinism, bad input."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from stable_baselines3 import SAC
from stable_baselines3.common.buffers import ReplayBuffer
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.env_util import make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy

from sb3_mbrl import MBPO, MixedReplayBuffer
from torchrl_mbrl.models import DynamicsModel


def tiny(**overrides: Any) -> dict[str, Any]:
    """Small networks and few steps: the whole file must stay within CI's budget."""
    kwargs: dict[str, Any] = dict(
        rollout_schedule=2,
        rollout_batch_size=64,
        model_train_freq=100,
        epoch_length=100,
        num_members=3,
        num_elites=2,
        gradient_steps=1,
        learning_starts=100,
        batch_size=32,
        hidden_sizes=(16, 16),
        max_epochs=3,
        trainer_kwargs=dict(min_steps=0),
        policy_kwargs=dict(net_arch=[16, 16]),
        eval_episodes=0,  # epoch rows from the training episodes: no evaluation env
        seed=0,
    )
    kwargs.update(overrides)
    return kwargs


class _Recorder:
    """A termination function that records what it is called with (env units)."""

    def __init__(self, fn: Any = None) -> None:
        self.fn = fn
        self.calls: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []

    def __call__(self, obs: torch.Tensor, action: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
        self.calls.append((obs.clone(), action.clone(), nxt.clone()))
        if self.fn is None:
            return torch.zeros(nxt.shape[:-1], dtype=torch.bool)
        return self.fn(obs, action, nxt)


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> MBPO:
    """One short Pendulum run shared by the read-only checks below."""
    model = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
    model.learn(300)
    return model


class TestMBPOTraining:
    def test_learns_a_few_hundred_steps(self, trained: MBPO) -> None:
        assert isinstance(trained, SAC)
        # the real buffer is the one SAC builds; the model pool sits beside it
        assert type(trained.replay_buffer) is ReplayBuffer
        assert isinstance(trained.mixed_buffer, MixedReplayBuffer)
        assert trained.mixed_buffer.real is trained.replay_buffer
        assert isinstance(trained.dynamics_model, DynamicsModel)
        assert trained.dynamics_model.learn_reward
        assert trained.num_timesteps == 300
        # fits at steps 101 and 201 (model_train_freq=100); the pool retains one epoch
        # (epoch_length / model_train_freq = 1 rollout) of 64 branches x 2 steps
        assert trained._num_model_fits == 2
        assert trained.model_pool.capacity == 2 * 64
        assert trained.model_pool.size() == 2 * 64
        logged = trained.logger.name_to_value
        for key in (
            "model/holdout_nll",
            "model/holdout_mse",
            "model/fresh_coverage_68",
            "model/rollout_length",
            "model/model_pool_size",
            "model/mean_branch_reward",
            "train/critic_loss",
        ):
            assert key in logged, key
        assert logged["model/elites"].count(" ") == 1  # two elites

    def test_model_fit_on_env_units_and_pool_in_buffer_scale(self, trained: MBPO) -> None:
        # Pendulum's torque is in [-2, 2]: the model's action inputs must be in those units,
        # the pool's actions in SB3's [-1, 1] scale.
        pool = trained.model_pool.rows()
        assert pool["actions"].abs().max() <= 1.0
        assert pool["actions"].abs().max() > 0.5
        _, act, _, _, _ = trained.real_transitions()
        assert np.abs(act).max() <= 1.0
        # input normaliser statistics of the action column match env units (std of U(-2, 2))
        action_std = float(trained.dynamics_model.input_std[-1])
        assert 0.9 < action_std < 1.4, action_std
        assert torch.isfinite(pool["next_observations"]).all()

    def test_mixed_batch_real_fraction(self, trained: MBPO) -> None:
        mixed = MixedReplayBuffer(trained.replay_buffer, trained.model_pool, real_ratio=0.25)
        assert mixed.num_real_samples(256) == 64
        assert mixed.sample(256).observations.shape == (256, 3)
        assert trained.mixed_buffer.num_real_samples(256) == round(0.05 * 256)

    def test_sb3_api_keeps_working(self, tmp_path: Path) -> None:
        calls = {"n": 0}

        class Count(BaseCallback):
            def _on_step(self) -> bool:
                calls["n"] += 1
                return True

        env = make_vec_env("Pendulum-v1", n_envs=2, seed=0)
        model = MBPO("MlpPolicy", env, **tiny(verbose=0))
        model.learn(220, callback=Count(), progress_bar=True)
        assert calls["n"] == 110  # one callback step per vec step
        assert model._env_id == "Pendulum-v1"
        assert model.model_pool.size() > 0
        mean, _ = evaluate_policy(model, env, n_eval_episodes=2)
        assert np.isfinite(mean)
        action, _ = model.predict(env.reset(), deterministic=True)
        assert action.shape == (2, 1)


class TestBranches:
    def test_terminations_from_task_fn_and_branches_stop(self) -> None:
        # Terminate where the model's next cos(theta) < 0: about half the rows.
        rec = _Recorder(lambda o, a, n: n[..., 0] < 0)
        model = MBPO(
            "MlpPolicy", "Pendulum-v1", **tiny(termination_fn=rec, model_train_freq=10_000)
        )
        model.learn(150)  # one fit and one rollout, at step 101
        pool = model.model_pool.rows()
        done = pool["dones"].bool()
        assert torch.equal(done, pool["next_observations"][:, 0] < 0)
        assert bool((pool["timeouts"] == 0).all())
        assert 0 < int(done[:64].sum()) < 64
        # step 2 continues only the branches that did not terminate at step 1
        assert model.model_pool.size() == 64 + (64 - int(done[:64].sum()))
        torch.testing.assert_close(
            pool["observations"][64:], pool["next_observations"][:64][~done[:64]]
        )
        # the termination function sees env-unit actions; the pool keeps them scaled
        called_actions = torch.cat([c[1] for c in rec.calls])
        torch.testing.assert_close(called_actions / 2.0, pool["actions"])
        # sampled model batch: dones = termination, timeouts 0
        batch = model.mixed_buffer.sample(128)
        n_real = model.mixed_buffer.num_real_samples(128)
        model_part = batch.dones[n_real:, 0].bool()
        assert torch.equal(model_part, batch.next_observations[n_real:, 0] < 0)

    def test_default_termination_is_registered_task(self) -> None:
        from torchrl_mbrl.envs import get_task, make_env

        model = MBPO("MlpPolicy", make_env("InvertedPendulum-v5"), **tiny())
        task = get_task("InvertedPendulum-v5")
        assert model._task is task
        obs = torch.tensor([[0.0, 0.5, 0.0, 0.0], [0.0, 0.1, 0.0, 0.0]])
        assert model._termination(obs, torch.zeros(2, 1), obs).tolist() == [True, False]

    def test_rollout_schedule_and_pool_capacity(self) -> None:
        model = MBPO(
            "MlpPolicy",
            "Pendulum-v1",
            **tiny(rollout_schedule=(2, 4, 1, 5), epoch_length=100, model_train_freq=50),
        )
        lengths = []
        for steps in (0, 200, 250, 300, 400, 1000):
            model.num_timesteps = steps
            lengths.append(model.rollout_length)
        assert lengths == [1, 1, 1, 3, 5, 5]
        # retain 1 epoch = 2 rollouts of 64 branches x length
        assert model._model_pool_capacity(3, num_real=1000) == 2 * 64 * 3
        # small-data rule: at most 20 branches per real transition
        assert model._model_pool_capacity(3, num_real=2) == 2 * 40 * 3

    def test_disagreement_extension_off_by_default_and_cuts_branches(self) -> None:
        default = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
        assert default.config.rollout_disagreement_threshold is None
        model = MBPO("MlpPolicy", "Pendulum-v1", **tiny(rollout_disagreement_threshold=0.0))
        model.learn(150)
        # disagreement is positive everywhere, so a zero threshold stores nothing
        assert model.model_pool.size() == 0
        assert model.logger.name_to_value["model/disagreement_stops"] == 64


class TestSaveLoad:
    def test_round_trip_predict_model_and_continue(self, trained: MBPO, tmp_path: Path) -> None:
        path = tmp_path / "mbpo.zip"
        trained.save(path)
        loaded = MBPO.load(path, env=make_vec_env("Pendulum-v1", n_envs=1, seed=1))
        obs = np.random.default_rng(0).normal(size=(8, 3)).astype(np.float32)
        np.testing.assert_array_equal(
            loaded.predict(obs, deterministic=True)[0], trained.predict(obs, deterministic=True)[0]
        )
        o, a = torch.as_tensor(obs), torch.ones(8, 1)
        p0, p1 = trained.dynamics_model.predict(o, a), loaded.dynamics_model.predict(o, a)
        torch.testing.assert_close(p1.next_obs_mean, p0.next_obs_mean)
        torch.testing.assert_close(p1.reward_mean, p0.reward_mean)
        torch.testing.assert_close(
            loaded.dynamics_model.input_std, trained.dynamics_model.input_std
        )
        torch.testing.assert_close(
            loaded.dynamics_model.elite_indices, trained.dynamics_model.elite_indices
        )
        s0 = trained.dynamics_model.trainer.optimizer.state_dict()["state"]
        s1 = loaded.dynamics_model.trainer.optimizer.state_dict()["state"]
        assert len(s0) > 0 and s0.keys() == s1.keys()
        torch.testing.assert_close(s1[0]["exp_avg"], s0[0]["exp_avg"])
        assert loaded._num_model_fits == 2 and loaded.num_timesteps == 300
        # load then learn continues (the model is refit on the loaded replay buffer)
        rb_path = tmp_path / "rb.pkl"
        trained.save_replay_buffer(rb_path)
        loaded.load_replay_buffer(rb_path)
        assert loaded.model_pool.size() == trained.model_pool.size()
        loaded.learn(100, reset_num_timesteps=False)
        assert loaded.num_timesteps == 400 and loaded._num_model_fits == 3

    def test_plain_sac_zip_refused_or_warm_start(self, tmp_path: Path) -> None:
        path = tmp_path / "sac.zip"
        sac = SAC("MlpPolicy", "Pendulum-v1", policy_kwargs=dict(net_arch=[16, 16]), seed=0)
        sac.save(path)
        with pytest.raises(ValueError, match="plain SAC"):
            MBPO.load(path)
        model = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
        with pytest.raises(ValueError, match="exact_match=False"):
            model.set_parameters(str(path))
        model.set_parameters(str(path), exact_match=False)
        for p_sac, p_mbpo in zip(sac.policy.parameters(), model.policy.parameters()):
            torch.testing.assert_close(p_mbpo, p_sac)


class TestDeterminism:
    def test_two_seeded_runs_identical_on_cpu(self) -> None:
        runs = []
        for _ in range(2):
            model = MBPO("MlpPolicy", "Pendulum-v1", **tiny(seed=3, device="cpu"))
            model.learn(220)
            runs.append(model)
        a, b = runs
        for pa, pb in zip(a.policy.parameters(), b.policy.parameters()):
            assert torch.equal(pa, pb)
        for pa, pb in zip(a.dynamics_model.parameters(), b.dynamics_model.parameters()):
            assert torch.equal(pa, pb)
        for key, value in a.model_pool.rows().items():
            assert torch.equal(value, b.model_pool.rows()[key]), key  # type: ignore[arg-type]


class TestBadInput:
    def test_discrete_actions_fail_early_as_sac(self) -> None:
        # the exception type SAC raises (SB3's own tests expect it)
        with pytest.raises(AssertionError):
            SAC("MlpPolicy", "CartPole-v1")
        with pytest.raises(AssertionError):
            MBPO("MlpPolicy", "CartPole-v1")

    def test_missing_termination_warns_naming_the_argument(
        self, caplog: pytest.LogCaptureFixture
    ) -> None:
        with caplog.at_level("WARNING", logger="sb3_mbrl.mbpo"):
            model = MBPO("MlpPolicy", "MountainCarContinuous-v0", **tiny())
        assert model.termination_model is not None
        notes = [r for r in caplog.records if "termination_fn=" in r.getMessage()]
        assert len(notes) == 1 and "extension" in notes[0].getMessage()

    def test_bad_schedule(self) -> None:
        with pytest.raises(ValueError, match="rollout_schedule"):
            MBPO("MlpPolicy", "Pendulum-v1", **tiny(rollout_schedule=(0, 10, 5, 1)))


class TestCLI:
    def test_mbrl_train_mbpo_writes_run_directory(self, tmp_path: Path) -> None:
        from torchrl_mbrl.cli import main

        out = tmp_path / "run"
        argv = [
            "train", "mbpo", "--env", "Pendulum-v1", "--steps", "200", "--seed", "0",
            "--out", str(out), "--epoch-length", "100", "--eval-episodes", "1",
            "--gradient-steps", "1", "--learning-starts", "100", "--batch-size", "32",
            "--rollout-schedule", "1", "--rollout-batch-size", "32", "--model-train-freq", "100",
            "--ensemble-size", "2", "--elites", "1", "--hidden", "8",
            "--max-epochs", "2", "--net-arch", "8", "--target-entropy", "-0.05", "--no-progress",
        ]  # fmt: skip
        assert main(argv) == 0
        for name in ("config.json", "progress.csv", "progress.json", "learning_curve.png",
                     "summary.json", "agent.zip"):  # fmt: skip
            assert (out / name).is_file(), name
        assert (out / "sb3" / "progress.csv").is_file()
        rows = json.loads((out / "progress.json").read_text())
        assert [(r["epoch"], r["env_steps"]) for r in rows] == [(0, 100), (1, 200)]
        assert all(np.isfinite(r["return"]) for r in rows)
        assert "model/holdout_nll" in rows[-1] and "model/rollout_length" in rows[-1]
        loaded = MBPO.load(out / "agent.zip")
        assert isinstance(loaded, MBPO) and loaded.target_entropy == pytest.approx(-0.05)
        config = json.loads((out / "config.json").read_text())
        assert config == loaded.config.to_dict() and config["model"]["num_members"] == 2


def test_vec_normalize_env_runs() -> None:
    from stable_baselines3.common.vec_env import VecNormalize

    env = VecNormalize(make_vec_env("Pendulum-v1", n_envs=1, seed=0))
    model = MBPO("MlpPolicy", env, **tiny())
    model.learn(150)
    pool = model.model_pool.rows()
    # branch starts are raw (unnormalised) real observations, like SB3's buffers
    assert model.model_pool.size() == 128
    obs, *_ = model.real_transitions()
    starts = pool["observations"][:64].numpy()
    assert all(bool((np.abs(obs - s).sum(1) < 1e-5).any()) for s in starts)


def _reach_goal_env_class() -> type:
    import gymnasium as gym
    from gymnasium import spaces

    class ReachGoalEnv(gym.Env):
        """A 2-D goal env, 6 steps an episode, that reports ``is_success`` at every step: true
        before the last step, and at the last step true for the episodes whose reset drew
        ``ends_in_success`` (``"seeded"``: half of them, from the reset seed), always
        (``"always"``) or never (``"never"``); the last step's value is what counts."""

        def __init__(self, last: str = "seeded") -> None:
            box = spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.observation_space = spaces.Dict(
                {"observation": box, "achieved_goal": box, "desired_goal": box})
            self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
            self.last, self._t, self._pos = last, 0, np.zeros(2, np.float32)
            self._goal, self.ends_in_success = np.zeros(2, np.float32), False

        def _obs(self) -> dict[str, np.ndarray]:
            return {"observation": self._pos.copy(), "achieved_goal": self._pos.copy(),
                    "desired_goal": self._goal.copy()}

        def compute_reward(self, achieved: np.ndarray, desired: np.ndarray, info: Any
                           ) -> np.ndarray:
            return -(np.linalg.norm(achieved - desired, axis=-1) > 0.1).astype(np.float32)

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            super().reset(seed=seed)
            self._t = 0
            self._pos = self.np_random.uniform(-0.5, 0.5, 2).astype(np.float32)
            self._goal = self.np_random.uniform(-0.5, 0.5, 2).astype(np.float32)
            self.ends_in_success = {"always": True, "never": False}.get(
                self.last, bool(self.np_random.integers(2)))
            return self._obs(), {}

        def step(self, action: np.ndarray):
            self._pos = np.clip(self._pos + 0.1 * np.asarray(action, np.float32), -1, 1)
            self._t += 1
            truncated = self._t >= 6
            obs = self._obs()
            reward = float(self.compute_reward(obs["achieved_goal"], obs["desired_goal"], None))
            success = self.ends_in_success if truncated else True
            return obs, reward, False, truncated, {"is_success": success}

    return ReachGoalEnv


@pytest.fixture(scope="module")
def goal_env_ids() -> dict[str, str]:
    import gymnasium as gym

    cls = _reach_goal_env_class()
    ids = {}
    for last in ("seeded", "always", "never"):
        env_id = f"mbrl-test/ReachGoal-{last}-v0"
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=cls, kwargs={"last": last})
        ids[last] = env_id
    return ids


def _never_terminates(obs: torch.Tensor, action: torch.Tensor, nxt: torch.Tensor) -> torch.Tensor:
    return torch.zeros(nxt.shape[:-1], dtype=torch.bool)


class TestEvaluationSuccess:
    """The epoch rows' ``success``: the evaluation episodes' ``info["is_success"]`` at their
    last step (SB3's ``EvalCallback``), only for envs that report it."""

    def test_success_rate_of_the_evaluation_episodes(self, goal_env_ids: dict[str, str]) -> None:
        import gymnasium as gym

        episodes = 8
        model = MBPO("MultiInputPolicy", goal_env_ids["seeded"],
                     termination_fn=_never_terminates,
                     **tiny(eval_episodes=episodes, buffer_size=500, epoch_length=60,
                            learning_starts=60, model_train_freq=60))
        model.learn(120)
        rows = model.history
        assert [r["env_steps"] for r in rows] == [60, 120]
        # the expected rate, replayed: the same reset seeds give the same draws (the policy's
        # actions cannot change them: they are drawn at reset)
        env = gym.make(goal_env_ids["seeded"]).unwrapped
        for epoch, row in enumerate(rows):
            seq = np.random.SeedSequence([model._stream_seeds["evaluation"], epoch])
            expected = []
            for seed in seq.generate_state(episodes):
                env.reset(seed=int(seed))
                expected.append(env.ends_in_success)
            assert row["success"] == pytest.approx(np.mean(expected))
            assert row["success"] in {k / episodes for k in range(episodes + 1)}
        # the existing keys stay: the mean return of the same episodes, and their spread
        for key in ("epoch", "env_steps", "return", "return_std", "episodes", "wall_time_s"):
            assert key in rows[-1], key
        assert list(rows[-1]).index("success") == list(rows[-1]).index("return_std") + 1

    def test_the_last_step_counts(self, goal_env_ids: dict[str, str]) -> None:
        # is_success is true at every step before the last: "never" must read 0, not 1
        for last, rate in (("never", 0.0), ("always", 1.0)):
            model = MBPO("MultiInputPolicy", goal_env_ids[last], termination_fn=_never_terminates,
                         **tiny(eval_episodes=3, buffer_size=200, epoch_length=30,
                                learning_starts=30, model_based=False))
            model.learn(30)
            assert model.history[-1]["success"] == rate
            assert model.evaluate().shape == (3,)  # evaluate() still returns the returns

    def test_no_success_key_without_is_success(self) -> None:
        model = MBPO("MlpPolicy", "Pendulum-v1",
                     **tiny(eval_episodes=1, epoch_length=100, model_based=False))
        model.learn(100)
        assert "success" not in model.history[-1]
        assert np.isfinite(model.history[-1]["return"])
