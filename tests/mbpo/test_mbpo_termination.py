"""The learned termination model (an extension): where no termination function is known."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from test_mbpo import tiny

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import get_task, make_env
from torchrl_mbrl.models import TerminationModel


def _tiny(**overrides: object) -> dict:
    """test_mbpo's tiny settings with length-1 branches and a quick termination fit."""
    return tiny(**{"rollout_schedule": 1, "termination_kwargs": dict(steps=50), **overrides})


def _hopper_random_transitions(steps: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random-action Hopper-v5 transitions: (obs, action, next_obs, terminated)."""
    env = make_env("Hopper-v5")  # the Task's observation (x position included)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows: list[tuple[np.ndarray, ...]] = []
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, size=3).astype(np.float32)
        nxt, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, nxt, np.float32(terminated)))
        obs = env.reset()[0] if terminated or truncated else nxt
    env.close()
    return tuple(np.stack(col).astype(np.float32) for col in zip(*rows))


class TestTerminationModel:
    def test_never_terminated_data_predicts_never(self) -> None:
        model = TerminationModel(3, seed=0)
        report = model.fit(torch.randn(200, 3), torch.zeros(200))
        assert report.num_terminal == 0 and report.steps == 0
        assert not bool(model(None, None, 100 * torch.randn(50, 3)).any())

    def test_learns_a_threshold_rule(self) -> None:
        gen = torch.Generator().manual_seed(0)
        x = torch.randn(2000, 2, generator=gen)
        y = x[:, 0] > 1.5  # ~7% terminal
        model = TerminationModel(2, steps=300, seed=0)
        report = model.fit(x, y)
        assert report.holdout_recall >= 0.9 and report.holdout_accuracy >= 0.9
        test = torch.randn(2000, 2, generator=gen)
        pred = model(None, None, test)
        truth = test[:, 0] > 1.5
        assert float((pred & truth).sum() / truth.sum()) >= 0.9

    def test_hopper_learned_vs_registered_task_termination(self) -> None:
        """Hopper-v5: learned termination vs the Task's on held-out real transitions.

        Random-action data (about 6% terminal), 3000 rows to train, 2000 held out.
        """
        obs, act, nxt, done = _hopper_random_transitions(5000, seed=0)
        task = get_task("Hopper-v5")
        truth = task.termination(torch.as_tensor(obs), torch.as_tensor(act), torch.as_tensor(nxt))
        # the Task reproduces the env's own flag: it is the reference on held-out rows
        assert torch.equal(truth.float(), torch.as_tensor(done))
        model = TerminationModel(obs.shape[1], seed=0)
        model.fit(torch.as_tensor(nxt[:3000]), torch.as_tensor(done[:3000]))
        pred = model(None, None, torch.as_tensor(nxt[3000:]))
        ref = truth[3000:]
        recall = float((pred & ref).sum() / ref.sum())
        precision = float((pred & ref).sum() / pred.sum())
        assert int(ref.sum()) >= 50
        assert recall >= 0.95, (recall, precision)
        assert precision >= 0.5, (recall, precision)


class TestMBPOLearnedTermination:
    def test_env_that_never_terminates(self) -> None:
        # MountainCarContinuous has no registered Task here; Pendulum-like: the first 150
        # random steps never reach the goal, so no real termination is seen
        env = gym.make("MountainCarContinuous-v0")
        model = MBPO("MlpPolicy", env, **_tiny())
        assert model.termination_model is not None and model._task is None
        model.learn(150)
        assert model._num_model_fits == 1
        rows = model.model_pool.rows()
        assert model.model_pool.size() == 64 and not bool(rows["dones"].any())
        logged = model.logger.name_to_value
        assert logged["model/termination_terminal_rows"] == 0
        assert "model/termination_holdout_accuracy" in logged

    def test_termination_fn_and_task_take_precedence(self) -> None:
        model = MBPO("MlpPolicy", "Hopper-v5", **_tiny())
        # the registered task over the standard observation MBPO's policy sees (no root x)
        assert model.termination_model is None
        assert model._task.env_id == "Hopper-v5" and model._task.observation == "standard"
        assert model._task.obs_dim == get_task("Hopper-v5").obs_dim - 1
        fn = lambda o, a, n: torch.zeros(n.shape[:-1], dtype=torch.bool)  # noqa: E731
        model = MBPO("MlpPolicy", gym.make("MountainCarContinuous-v0"), **_tiny(termination_fn=fn))
        assert model.termination_model is None and model._termination is fn

    def test_learned_on_terminations_not_timeouts(self) -> None:
        env = gym.make("MountainCarContinuous-v0", max_episode_steps=5)  # truncations only
        model = MBPO("MlpPolicy", env, **_tiny())
        model.learn(150)
        rb = model.replay_buffer
        assert rb.dones[: rb.size()].sum() >= 20  # 30 truncated episodes were stored...
        # ...and the termination model saw none of them as a termination
        assert model.model_stats["termination_terminal_rows"] == 0
        assert not bool(model.model_pool.rows()["dones"].any())
