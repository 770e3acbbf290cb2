"""MBPO where SAC runs: SAC's signature and types, composed buffers, Dict/goal observations."""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium import spaces
from stable_baselines3 import SAC, HerReplayBuffer
from stable_baselines3.common.buffers import DictReplayBuffer, NStepReplayBuffer, ReplayBuffer
from stable_baselines3.common.envs import BitFlippingEnv
from test_mbpo import tiny

from sb3_mbrl import MBPO, MixedReplayBuffer
from torchrl_mbrl.models import DynamicsModel


class MatrixActionEnv(gym.Env):
    """Box (2, 2) actions, (3,) observations, no Task and no termination (time limit only)."""

    def __init__(self) -> None:
        self.action_space = spaces.Box(-2.0, 2.0, (2, 2), np.float32)
        self.observation_space = spaces.Box(-10.0, 10.0, (3,), np.float32)
        self._state = np.zeros(3, np.float32)
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._state = self.np_random.normal(size=3).astype(np.float32)
        self._t = 0
        return self._state.copy(), {}

    def step(self, action: np.ndarray):
        assert action.shape == (2, 2)
        self._state = np.clip(0.9 * self._state + 0.1 * action.reshape(-1)[:3], -10, 10)
        self._t += 1
        reward = -float(np.square(self._state).sum())
        return self._state.astype(np.float32), reward, False, self._t >= 50, {}


class ImageDictEnv(gym.Env):
    """Dict observation with a vector, an image and a discrete entry (as SB3's test env)."""

    def __init__(self) -> None:
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.observation_space = spaces.Dict(
            {
                "img": spaces.Box(0, 255, (1, 36, 36), np.uint8),
                "vec": spaces.Box(-5.0, 5.0, (2,), np.float32),
                "discrete": spaces.Discrete(3),
            }
        )
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.observation_space.seed(seed)
        self._t = 0
        return self.observation_space.sample(), {}

    def step(self, action: np.ndarray):
        self._t += 1
        return self.observation_space.sample(), 0.0, False, self._t >= 30, {}


SMALL_CNN = dict(net_arch=[16], features_extractor_kwargs=dict(cnn_output_dim=8))


class TestSACSignature:
    def test_positional_parameters_in_sacs_order(self) -> None:
        sac = list(inspect.signature(SAC.__init__).parameters.values())
        mbpo = list(inspect.signature(MBPO.__init__).parameters.values())
        assert [p.name for p in mbpo[: len(sac)]] == [p.name for p in sac]
        assert all(p.kind == p.POSITIONAL_OR_KEYWORD for p in mbpo[: len(sac)])
        # then MBPO's keyword-only arguments and the config overrides (**overrides)
        assert all(p.kind in (p.KEYWORD_ONLY, p.VAR_KEYWORD) for p in mbpo[len(sac) :])
        model = MBPO("MlpPolicy", "Pendulum-v1", 1e-3, 5000, **tiny(policy_kwargs=None))
        assert model.learning_rate == 1e-3 and model.buffer_size == 5000

    def test_multi_dim_box_action_flattened_for_the_model(self) -> None:
        model = MBPO("MlpPolicy", MatrixActionEnv(), **tiny())
        assert model.action_dim == 4 and model.dynamics_model.action_dim == 4
        model.learn(150)  # one model fit and one rollout: used to crash in _unscale_action
        assert model._num_model_fits == 1 and model.model_pool.size() > 0
        assert model.predict(np.zeros(3, np.float32))[0].shape == (2, 2)

    def test_unsupported_spaces_raise_sacs_exception_types(self) -> None:
        with pytest.raises(AssertionError):  # SAC's type for a discrete action space
            MBPO("MlpPolicy", "CartPole-v1")
        image = spaces.Box(0, 255, (3, 32, 32), np.uint8)
        env = gym.make("Pendulum-v1")
        env.observation_space = image  # construction refuses it before any step
        with pytest.raises(ValueError, match=r"Images \(CnnPolicy\)"):
            MBPO("CnnPolicy", env)
        env.observation_space = spaces.Discrete(4)
        with pytest.raises(ValueError, match="Discrete/MultiDiscrete observations"):
            MBPO("MlpPolicy", env)

    def test_get_parameters_only_float_and_elites_saved_alongside(self, tmp_path: Path) -> None:
        model = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
        model.learn(150)
        for name, state in model.get_parameters().items():
            for key, value in state.items():
                if isinstance(value, torch.Tensor) and name != "policy":
                    assert value.is_floating_point(), (name, key)
        model.dynamics_model.ensemble.set_elites(torch.tensor([2, 0]))
        model.save(tmp_path / "m.zip")
        loaded = MBPO.load(tmp_path / "m.zip")
        assert loaded.dynamics_model.elite_indices.tolist() == [2, 0]
        # perturbing every parameter tensor (what generic SB3 code does) works
        params = model.get_parameters()
        for state in params.values():
            for key in state:
                if isinstance(state[key], torch.Tensor):
                    state[key] = state[key] + 1.0
        model.set_parameters(params, exact_match=True)

    def test_replay_buffer_device_only_stores_the_attribute(self) -> None:
        model = MBPO("MlpPolicy", "Pendulum-v1", **tiny())
        model.learn(150)
        model.replay_buffer.device = torch.device("meta")  # SAC's buffer only stores it
        assert model.replay_buffer.device == torch.device("meta")
        # the model side reads the buffer's numpy arrays and works on the agent's device: a
        # refit and a branch rollout after the change run and fill the pool on the CPU
        before = model.model_pool.rows()["actions"].clone()
        model.train_dynamics_model()
        stats = model.generate_branches()
        assert stats["branch_transitions"] > 0
        rows = model.model_pool.rows()
        assert {t.device.type for t in rows.values()} == {"cpu"}
        assert torch.isfinite(rows["actions"]).all() and torch.isfinite(rows["rewards"]).all()
        assert not torch.equal(rows["actions"], before)  # new rows, not the old ones
        assert next(model.dynamics_model.parameters()).device.type == "cpu"
        assert next(model.policy.parameters()).device.type == "cpu"
        # SAC's minibatch lands on the buffer's device, as SAC's own sample does: real rows
        # and the pool's model rows alike
        batch = model.mixed_buffer.sample(32)
        assert model.mixed_buffer.num_real_samples(32) < 32
        assert batch.actions.device.type == "meta" and batch.rewards.device.type == "meta"

    def test_optimize_memory_usage_as_sac(self) -> None:
        model = MBPO(
            "MlpPolicy",
            "Pendulum-v1",
            optimize_memory_usage=True,
            replay_buffer_kwargs=dict(handle_timeout_termination=False),  # as SAC needs
            **tiny(buffer_size=300),
        )
        assert model.replay_buffer.optimize_memory_usage
        model.learn(150)
        obs, _, nxt, _, _ = model.real_transitions()
        # next_obs read from the following row, as SB3's memory-optimised buffer stores it
        np.testing.assert_array_equal(nxt[:-1][:10], obs[1:][:10])


class TestComposedBuffer:
    def test_n_steps_builds_sacs_n_step_buffer(self) -> None:
        model = MBPO("MlpPolicy", "Pendulum-v1", n_steps=3, **tiny())
        assert type(model.replay_buffer) is NStepReplayBuffer
        assert model.replay_buffer.n_steps == 3
        model.learn(150)
        batch = model.mixed_buffer.sample(64)
        n_real = model.mixed_buffer.num_real_samples(64)
        assert batch.discounts is not None
        torch.testing.assert_close(
            batch.discounts[n_real:], torch.full((64 - n_real, 1), model.gamma)
        )

    @pytest.mark.parametrize("cls", [ReplayBuffer, NStepReplayBuffer])
    def test_user_class_and_kwargs_kept(self, cls: type) -> None:
        kwargs = {"n_steps": 4, "gamma": 0.95} if cls is NStepReplayBuffer else {}
        model = MBPO(
            "MlpPolicy",
            "Pendulum-v1",
            replay_buffer_class=cls,
            replay_buffer_kwargs=kwargs,
            **tiny(),
        )
        assert type(model.replay_buffer) is cls
        if cls is NStepReplayBuffer:
            assert model.replay_buffer.n_steps == 4 and model.replay_buffer.gamma == 0.95

    def test_old_mixed_buffer_class_argument_is_deprecated(self) -> None:
        with pytest.warns(DeprecationWarning, match="MixedReplayBuffer"):
            model = MBPO(
                "MlpPolicy",
                "Pendulum-v1",
                replay_buffer_class=MixedReplayBuffer,  # type: ignore[arg-type]
                replay_buffer_kwargs={"real_ratio": 0.2},
                **tiny(),
            )
        assert type(model.replay_buffer) is ReplayBuffer and model.config.real_ratio == 0.2

    def test_non_finite_branch_rows_are_cut_and_logged(self) -> None:
        class NaNModel(DynamicsModel):
            def sample(self, obs: torch.Tensor, action: torch.Tensor, *a: Any, **k: Any):
                nxt, rew, member = super().sample(obs, action, *a, **k)
                nxt = nxt.clone()
                nxt[::4, 0] = float("nan")  # a quarter of the rows
                return nxt, rew, member

        model = MBPO("MlpPolicy", "Pendulum-v1", **tiny(dynamics_model_class=NaNModel))
        model.learn(150)
        rows = model.model_pool.rows()
        assert all(bool(torch.isfinite(v).all()) for v in rows.values())  # type: ignore[arg-type]
        cut = model.logger.name_to_value.get(
            "model/nonfinite_rows_cut", model.model_stats["nonfinite_rows_cut"]
        )
        assert cut == model.model_stats["nonfinite_rows_cut"] > 0
        # 64 branches x 2 steps; a quarter cut at each step (and those branches end)
        assert model.model_pool.size() == 48 + 36


class TestDictObservations:
    def test_goal_env_with_her(self, tmp_path: Path) -> None:
        env = BitFlippingEnv(n_bits=4, continuous=True, max_steps=8)
        model = MBPO(
            "MultiInputPolicy", env, replay_buffer_class=HerReplayBuffer, **tiny(buffer_size=1000)
        )
        assert type(model.replay_buffer) is HerReplayBuffer
        assert model.obs_keys == ["observation", "achieved_goal", "desired_goal"]
        # the model predicts observation + achieved_goal, not the desired goal
        assert model.dynamics_model.obs_dim == 8 and not model.dynamics_model.learn_reward
        model.learn(150)
        rows = model.model_pool.rows()
        obs, nxt = rows["observations"], rows["next_observations"]
        assert isinstance(obs, dict) and isinstance(nxt, dict)
        # desired_goal carried unchanged; MultiBinary entries predicted as {0, 1}
        assert torch.equal(obs["desired_goal"], nxt["desired_goal"])
        assert bool(((nxt["achieved_goal"] == 0) | (nxt["achieved_goal"] == 1)).all())
        # model rewards are the env's own compute_reward of the predicted achieved goal
        expected = env.compute_reward(
            nxt["achieved_goal"].numpy(), nxt["desired_goal"].numpy(), None
        )
        np.testing.assert_allclose(rows["rewards"].numpy(), expected)
        # save/load: the key order, the real buffer's class and contents, the model pool
        model.save(tmp_path / "her.zip")
        model.save_replay_buffer(tmp_path / "rb.pkl")
        loaded = MBPO.load(tmp_path / "her.zip", env=env)
        loaded.load_replay_buffer(tmp_path / "rb.pkl")
        assert loaded.obs_keys == model.obs_keys
        assert type(loaded.replay_buffer) is HerReplayBuffer
        pos = model.replay_buffer.pos
        np.testing.assert_array_equal(
            loaded.replay_buffer.observations["observation"][:pos],
            model.replay_buffer.observations["observation"][:pos],
        )
        assert loaded.model_pool.size() == model.model_pool.size()
        torch.testing.assert_close(loaded.model_pool.rows()["rewards"], rows["rewards"])
        term_a, term_b = model.termination_model, loaded.termination_model
        assert term_a is not None and term_b is not None
        for pa, pb in zip(term_a.parameters(), term_b.parameters()):
            assert torch.equal(pa, pb)
        loaded.learn(100, reset_num_timesteps=False)
        assert loaded._num_model_fits == model._num_model_fits + 1

    def test_goal_env_loads_without_env(self, tmp_path: Path) -> None:
        env = BitFlippingEnv(n_bits=4, continuous=True)
        MBPO("MultiInputPolicy", env, **tiny(buffer_size=100)).save(tmp_path / "goal.zip")
        # predict-only load: the model is rebuilt as saved (env rewards, no reward head)
        bare = MBPO.load(tmp_path / "goal.zip")
        assert not bare.dynamics_model.learn_reward
        assert bare.predict(env.reset()[0], deterministic=True)[0].shape == (4,)

    def test_dict_with_image_and_discrete_entries_carries_them(self) -> None:
        model = MBPO(
            "MultiInputPolicy", ImageDictEnv(), **tiny(policy_kwargs=SMALL_CNN, buffer_size=500)
        )
        assert type(model.replay_buffer) is DictReplayBuffer
        assert model.dynamics_model.obs_dim == 2  # only "vec" is modelled
        model.learn(150)
        rows = model.model_pool.rows()
        for key in ("img", "discrete"):
            assert torch.equal(rows["observations"][key], rows["next_observations"][key])  # type: ignore[index]
        assert rows["observations"]["img"].dtype == torch.uint8  # type: ignore[index]

    def test_key_order_mismatch_refused_on_load(self, tmp_path: Path) -> None:
        model = MBPO(
            "MultiInputPolicy", ImageDictEnv(), **tiny(policy_kwargs=SMALL_CNN, buffer_size=500)
        )
        model.obs_keys = ["img", "vec", "discrete"]  # as if saved from another layout
        model.save(tmp_path / "m.zip")
        with pytest.raises(ValueError, match="key order"):
            MBPO.load(tmp_path / "m.zip", env=ImageDictEnv())
