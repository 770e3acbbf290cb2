"""MBPO's policy sees the env's own observation: the one SB3's SAC sees on the same id."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from test_mbpo import tiny

from sb3_mbrl import MBPO
from torchrl_mbrl.envs import make_env

# the ids whose registered Task keeps more than gymnasium's standard observation (root x)
LOCOMOTION = ["HalfCheetah-v5", "Hopper-v5", "Walker2d-v5"]


class TestObservationSpace:
    @pytest.mark.parametrize("env_id", [*LOCOMOTION, "InvertedPendulum-v5"])
    def test_id_and_instance_match_sac(self, env_id: str) -> None:
        sac = SAC("MlpPolicy", env_id)
        by_id = MBPO("MlpPolicy", env_id, **tiny())
        by_env = MBPO("MlpPolicy", gym.make(env_id), **tiny())
        assert by_id.observation_space == sac.observation_space
        assert by_env.observation_space == sac.observation_space
        # the termination is the task's, over that observation (not a learned one)
        for model in (by_id, by_env):
            assert model.termination_model is None
            assert model._task is not None and model._task.obs_dim == sac.observation_space.shape[0]

    def test_make_env_observation_still_accepted(self) -> None:
        # a user who built the task's observation (root x kept) gets the task itself
        model = MBPO("MlpPolicy", make_env("Hopper-v5"), **tiny())
        assert model.observation_space.shape == (12,)
        assert model._task.observation == "make_env"

    def test_other_observation_refused_with_both_fixes(self) -> None:
        env = gym.wrappers.FlattenObservation(
            gym.wrappers.FilterObservation(
                gym.wrappers.TransformObservation(
                    gym.make("Hopper-v5"), lambda o: {"a": o[:5]},
                    gym.spaces.Dict({"a": gym.spaces.Box(-np.inf, np.inf, (5,), np.float64)}),
                ),
                ["a"],
            )
        )
        with pytest.raises(ValueError, match=r"11 or 12 observation dims, the env has 5"):
            MBPO("MlpPolicy", env, **tiny())


class TestTrainsOnStandardObservation:
    def test_hopper_instance_learns_and_branches_terminate(self) -> None:
        model = MBPO("MlpPolicy", gym.make("Hopper-v5"), **tiny())
        model.learn(300)
        assert model.num_timesteps == 300
        assert model.model_pool.size() > 0
        # the standard-observation termination ends model branches: Hopper's health bounds
        # on z (obs[0]) and pitch (obs[1]) in this observation
        obs = th.zeros(2, 11, dtype=th.float32)
        obs[:, 0] = th.tensor([1.25, 0.5])  # healthy height, then fallen
        done = model._termination(obs, th.zeros(2, 3), obs)
        assert done.tolist() == [False, True]


class TestSacPolicyLoads:
    def test_sac_saved_on_gymnasium_make_loads_into_mbpo_and_acts(self, tmp_path) -> None:
        env_id = "HalfCheetah-v5"
        sac = SAC("MlpPolicy", gym.make(env_id), policy_kwargs=dict(net_arch=[16, 16]), seed=0)
        sac.save(tmp_path / "sac.zip")
        model = MBPO("MlpPolicy", gym.make(env_id), **tiny())
        model.set_parameters(str(tmp_path / "sac.zip"), exact_match=False)
        obs = np.stack([gym.make(env_id).reset(seed=s)[0] for s in range(4)])
        expected, _ = SAC.load(tmp_path / "sac.zip").predict(obs, deterministic=True)
        actions, _ = model.predict(obs, deterministic=True)
        np.testing.assert_allclose(actions, expected, rtol=0, atol=1e-6)
        assert not np.allclose(actions, 0.0)


class TestSavedObservation:
    def test_round_trip_by_id_keeps_the_standard_observation(self, tmp_path) -> None:
        model = MBPO("MlpPolicy", "Hopper-v5", **tiny())
        model.save(tmp_path / "agent.zip")
        loaded = MBPO.load(tmp_path / "agent.zip", env="Hopper-v5")
        assert loaded.observation_space.shape == (11,)
        assert loaded._made_env_observation == "standard"

    def test_zip_saved_before_the_standard_observation_resumes_on_its_own(
        self, tmp_path
    ) -> None:
        # an agent saved by earlier versions: built from the id with make_env's observation,
        # and no _made_env_observation in its zip
        model = MBPO("MlpPolicy", make_env("Hopper-v5"), **tiny())
        model._made_env_id = "Hopper-v5"
        del model._made_env_observation
        model.save(tmp_path / "agent.zip")
        loaded = MBPO.load(tmp_path / "agent.zip", env="Hopper-v5")
        assert loaded.observation_space.shape == (12,)
        assert loaded._made_env_observation == "make_env"
        loaded.learn(150)
