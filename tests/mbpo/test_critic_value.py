"""SACStateValue: an SB3 agent's critic as a state-value function on flat observations."""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from sb3_mbrl.value import SACStateValue
from torchrl_mbrl.envs import make_env

SMALL = dict(learning_starts=50, batch_size=32, gradient_steps=1,
             policy_kwargs=dict(net_arch=[32, 32]), seed=0)


@pytest.fixture(scope="module")
def pendulum_agent() -> SAC:
    return SAC("MlpPolicy", "Pendulum-v1", **SMALL).learn(80)


def _states(n: int, dim: int, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-1.0, 1.0, (n, dim)).astype(np.float32)


def _critic_min(agent: SAC, obs: object, env_action: np.ndarray) -> np.ndarray:
    # SB3's own path: predict gives env-unit actions, the critic takes them rescaled to [-1, 1]
    obs_t, _ = agent.policy.obs_to_tensor(obs)
    act_t = th.as_tensor(agent.policy.scale_action(env_action), device=agent.device)
    with th.no_grad():
        q = th.cat(agent.critic(obs_t, act_t), dim=-1)
    return q.min(-1).values.cpu().numpy()


def test_deterministic_value_equals_the_critic_at_the_policy_action(pendulum_agent: SAC) -> None:
    obs = _states(64, 3)
    action, _ = pendulum_agent.predict(obs, deterministic=True)
    expected = _critic_min(pendulum_agent, obs, action)
    value = SACStateValue(pendulum_agent)(th.as_tensor(obs))
    assert value.shape == (64,)
    np.testing.assert_allclose(value.numpy(), expected, rtol=1e-5, atol=1e-5)
    # batch dims are kept: [4, 16, 3] -> [4, 16]
    nested = SACStateValue(pendulum_agent)(th.as_tensor(obs).reshape(4, 16, 3))
    np.testing.assert_allclose(nested.reshape(-1).numpy(), expected, rtol=1e-5, atol=1e-5)


def test_sampled_value_is_the_expectation_over_the_policy(pendulum_agent: SAC) -> None:
    obs = th.as_tensor(_states(8, 3, seed=1))
    sampled = SACStateValue(pendulum_agent, num_action_samples=4000, seed=0)(obs)
    # reference by SB3's own sampler (actor.action_log_prob draws from torch's global RNG)
    th.manual_seed(0)
    with th.no_grad():
        qs = []
        for _ in range(400):
            action, _ = pendulum_agent.actor.action_log_prob(obs)
            qs.append(th.cat(pendulum_agent.critic(obs, action), -1).min(-1).values)
    reference = th.stack(qs).mean(0)
    np.testing.assert_allclose(sampled.numpy(), reference.numpy(), rtol=0.02, atol=0.05)
    soft = SACStateValue(pendulum_agent, num_action_samples=4000, soft=True, seed=0)(obs)
    with th.no_grad():
        _, log_prob = pendulum_agent.actor.action_log_prob(obs.repeat(400, 1))
    alpha = th.exp(pendulum_agent.log_ent_coef.detach())
    entropy_term = (-alpha * log_prob.reshape(400, 8)).mean(0)
    np.testing.assert_allclose((soft - sampled).numpy(), entropy_term.numpy(), atol=0.05)


def test_goal_dict_agent_reads_make_env_flat_observations() -> None:
    import gymnasium_robotics  # noqa: F401
    from stable_baselines3 import HerReplayBuffer

    agent = SAC("MultiInputPolicy", "FetchReach-v4", replay_buffer_class=HerReplayBuffer,
                **SMALL).learn(60)
    flat_env = make_env("FetchReach-v4", seed=0)
    dict_env = gym.make("FetchReach-v4")
    obs_dict, _ = dict_env.reset(seed=0)
    flat, _ = flat_env.reset(seed=0)
    batch = {k: v[None] for k, v in obs_dict.items()}
    action, _ = agent.predict(batch, deterministic=True)
    expected = _critic_min(agent, batch, action)
    value = SACStateValue(agent)(th.as_tensor(flat[None], dtype=th.float32))
    np.testing.assert_allclose(value.numpy(), expected, rtol=1e-5, atol=1e-5)


def test_vec_normalize_statistics_are_applied() -> None:
    venv = VecNormalize(DummyVecEnv([lambda: gym.make("Pendulum-v1")]), norm_reward=False)
    agent = SAC("MlpPolicy", venv, **SMALL).learn(80)
    raw = _states(16, 3, seed=2) * 3.0
    normalized = venv.normalize_obs(raw)
    action, _ = agent.predict(normalized, deterministic=True)
    expected = _critic_min(agent, normalized, action)
    value = SACStateValue(agent, vec_normalize=venv)(th.as_tensor(raw))
    np.testing.assert_allclose(value.numpy(), expected, rtol=1e-5, atol=1e-5)
    unnormalized = SACStateValue(agent)(th.as_tensor(raw))
    assert not np.allclose(unnormalized.numpy(), expected, atol=1e-3)


def test_an_mbpo_agent_is_a_sac_agent_here() -> None:
    from sb3_mbrl import MBPO

    agent = MBPO("MlpPolicy", "Pendulum-v1", **SMALL)
    obs = _states(16, 3, seed=3)
    action, _ = agent.predict(obs, deterministic=True)
    value = SACStateValue(agent)(th.as_tensor(obs))
    np.testing.assert_allclose(value.numpy(), _critic_min(agent, obs, action), rtol=1e-5,
                               atol=1e-5)


def test_tensordict_module_and_refusals(pendulum_agent: SAC) -> None:
    from tensordict import TensorDict

    module = SACStateValue(pendulum_agent).as_tensordict_module()
    td = module(TensorDict({"observation": th.zeros(5, 3)}, [5]))
    assert td["state_value"].shape == (5, 1)
    with pytest.raises(ValueError, match="num_action_samples"):
        SACStateValue(pendulum_agent, soft=True)
    with pytest.raises(ValueError, match=r"\[\*, 3\]"):
        SACStateValue(pendulum_agent)(th.zeros(2, 4))
    with pytest.raises(TypeError, match="SAC or MBPO"):
        SACStateValue(object())  # type: ignore[arg-type]


@pytest.mark.parametrize("propagation", ["ts1", "tsinf"])
def test_plans_with_the_critic_at_the_horizon_in_torchrl_rollouts(
    pendulum_agent: SAC, propagation: str
) -> None:
    from torchrl.collectors import Collector
    from torchrl.envs import DoubleToFloat, GymEnv, InitTracker, TransformedEnv

    from torchrl_mbrl.envs import ModelEnv, get_task
    from torchrl_mbrl.models import DynamicsModel
    from torchrl_mbrl.planners import PETSPlanner

    task = get_task("Pendulum-v1")
    model = DynamicsModel(3, 1, task=task, num_members=3, num_elites=2, hidden_sizes=(16,),
                          seed=0, trainer_kwargs={"max_epochs": 3, "min_steps": 0})
    obs = th.as_tensor(_states(200, 3, seed=4))
    act = th.rand(200, 1) * 4 - 2
    model.fit(obs, act, obs + 0.05 * act)
    value = SACStateValue(pendulum_agent)
    planner = PETSPlanner(
        ModelEnv(model, task, action_low=-2.0, action_high=2.0, propagation=propagation, seed=0),
        planning_horizon=4, optim_steps=2, num_candidates=16, top_k=4, num_particles=4,
        propagation=propagation, terminal_value=value, discount=pendulum_agent.gamma, seed=0,
    )
    real = TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())
    real.append_transform(InitTracker())
    td = real.rollout(5, planner)
    assert td["action"].shape == (5, 1) and bool(td["action"].abs().le(2.0).all())
    info = planner.last_info
    assert 0.0 < info["terminal_share"] <= 1.0
    assert math.isfinite(info["terminal_value"])
    frames = sum(b.numel() for b in Collector(real, planner, frames_per_batch=4, total_frames=8))
    assert frames == 8
