"""The PILCO cart-pole swing-up env: physics, integrator accuracy, reward, success flag, API."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import torchrl_mbrl  # noqa: F401  (registers mbrl/CartPoleSwingUp-v0)
from torchrl_mbrl.envs import get_task
from torchrl_mbrl.envs.cartpole_swingup import CartPoleSwingUpEnv

M, m, l, g, b = 0.5, 0.5, 0.5, 9.82, 0.1
ENERGY_SCALE = 0.5 * m * g * l  # J; the potential energy of the pole's centre of mass at l / 2
# Full swings: from near upright at rest, over the top with speed, a large pendulum swing.
SWING_STATES = [[0.0, 0.0, np.pi - 0.05, 0.0], [0.3, 1.0, 3.0, 2.0], [0.0, -0.5, 1.5, -4.0]]


def lagrangian_accelerations(state: np.ndarray, force: float, friction: float) -> np.ndarray:
    """``(x_ddot, theta_ddot)`` by solving the mass-matrix form ``A q_ddot = rhs`` of the EOM."""
    _, x_dot, theta, theta_dot = state
    s, c = np.sin(theta), np.cos(theta)
    mass_matrix = np.array([[M + m, 0.5 * m * l * c], [0.5 * m * l * c, m * l**2 / 3.0]])
    rhs = np.array(
        [force - friction * x_dot + 0.5 * m * l * s * theta_dot**2, -0.5 * m * g * l * s]
    )
    return np.linalg.solve(mass_matrix, rhs)


def momentum(state: np.ndarray) -> float:
    """Horizontal momentum, conserved without friction and force."""
    return (M + m) * state[1] + 0.5 * m * l * np.cos(state[2]) * state[3]


def free_rollout(env: CartPoleSwingUpEnv, state: list[float], steps: int = 40) -> np.ndarray:
    obs, _ = env.reset(options={"state": state})
    states = [obs]
    for _ in range(steps):
        obs, *_ = env.step(np.zeros(1, dtype=np.float32))
        states.append(obs)
    return np.stack(states)


class TestPhysics:
    def test_equations_match_lagrangian(self) -> None:
        env = CartPoleSwingUpEnv()
        rng = np.random.default_rng(0)
        for _ in range(20):
            state = rng.normal(size=4) * np.array([1.0, 2.0, 3.0, 5.0])
            force = float(rng.uniform(-10, 10))
            deriv = env.state_derivative(state, force)
            np.testing.assert_allclose(deriv[[0, 2]], state[[1, 3]])
            np.testing.assert_allclose(
                deriv[[1, 3]], lagrangian_accelerations(state, force, b), rtol=1e-12, atol=1e-12
            )

    def test_hanging_down_is_stable_and_upright_unstable(self) -> None:
        env = CartPoleSwingUpEnv(friction=0.0)
        small = 1e-3
        # theta = 0 hangs down: a small angle accelerates back towards 0 ...
        assert env.state_derivative(np.array([0.0, 0.0, small, 0.0]), 0.0)[3] < 0
        # ... and theta = pi is upright: a small offset grows.
        assert env.state_derivative(np.array([0.0, 0.0, np.pi + small, 0.0]), 0.0)[3] > 0

    @pytest.mark.parametrize("state", SWING_STATES)
    @pytest.mark.filterwarnings("ignore:.*maximum and minimum values are equal")
    def test_energy_and_momentum_conserved_without_friction_and_force(
        self, state: list[float]
    ) -> None:
        env = gym.make("mbrl/CartPoleSwingUp-v0", friction=0.0, max_force=0.0).unwrapped
        states = free_rollout(env, state)
        energy = env.energy(states)
        # Large swings (theta covers a wide range), yet energy drifts < 1e-6 of m g l / 2.
        assert np.ptp(states[:, 2]) > 1.0
        assert np.abs(energy - energy[0]).max() < 1e-6 * ENERGY_SCALE
        p = np.array([momentum(s) for s in states])
        assert np.abs(p - p[0]).max() < 1e-6

    @pytest.mark.parametrize("state", SWING_STATES)
    def test_one_euler_step_per_dt_would_fail_the_energy_tolerance(
        self, state: list[float]
    ) -> None:
        env = CartPoleSwingUpEnv(friction=0.0, max_force=0.0)
        s = np.asarray(state, dtype=np.float64)
        e0 = env.energy(s)
        drift = 0.0
        for _ in range(40):
            s = s + env.dt * env.state_derivative(s, 0.0)
            drift = max(drift, abs(env.energy(s) - e0))
        assert drift > 1e-2 * ENERGY_SCALE  # 10^4 times the tolerance the RK4 integrator meets

    def test_rk4_substeps_converge(self) -> None:
        """Under random forces, states agree with a 10x finer integration to 1e-5."""
        actions = np.random.default_rng(0).uniform(-10, 10, size=(40, 1)).astype(np.float32)
        trajectories = []
        for substeps in (20, 200):
            env = CartPoleSwingUpEnv(substeps=substeps)
            env.reset(options={"state": [0.0, 0.0, 0.1, 0.0]})
            trajectories.append(np.stack([env.step(a)[0] for a in actions]))
        np.testing.assert_allclose(trajectories[0], trajectories[1], atol=1e-5)

    def test_friction_dissipates_energy(self) -> None:
        env = CartPoleSwingUpEnv(max_force=0.0)  # friction 0.1 on the cart
        energy = env.energy(free_rollout(env, [0.0, 2.0, 2.0, 1.0]))
        # dE/dt = -b x_dot^2 <= 0
        assert (np.diff(energy) <= 1e-9).all()
        assert energy[-1] < energy[0] - 0.05


class TestRewardAndSuccess:
    def test_reward_values(self) -> None:
        env = CartPoleSwingUpEnv()
        # Upright at the origin: the tip is on the target.
        assert env.reward_of(np.array([0.0, 0.0, np.pi, 0.0])) == pytest.approx(1.0)
        # Hanging down: d = 2 l = 1 m, reward exp(-1 / (2 * 0.25^2)).
        assert env.reward_of(np.zeros(4)) == pytest.approx(np.exp(-8.0), rel=1e-12)
        # Upright with the cart 0.25 m off: d = 0.25, reward exp(-1/2).
        assert env.reward_of(np.array([0.25, 0.0, np.pi, 0.0])) == pytest.approx(np.exp(-0.5))

    def test_step_reward_equals_task_and_tip_geometry(self) -> None:
        env = gym.make("mbrl/CartPoleSwingUp-v0")
        task = get_task("mbrl/CartPoleSwingUp-v0")
        obs, _ = env.reset(seed=3)
        rng = np.random.default_rng(3)
        for _ in range(40):
            action = rng.uniform(-10, 10, size=1).astype(np.float32)
            next_obs, reward, terminated, _, info = env.step(action)
            x, theta = next_obs[0], next_obs[2]
            tip = np.array([x + l * np.sin(theta), -l * np.cos(theta)])
            d = np.linalg.norm(tip - np.array([0.0, l]))
            assert info["tip_distance"] == pytest.approx(d, rel=1e-12, abs=1e-12)
            assert reward == pytest.approx(np.exp(-(d**2) / (2 * 0.25**2)), rel=1e-12)
            task_reward = task.reward(
                torch.as_tensor(obs), torch.as_tensor(action), torch.as_tensor(next_obs)
            )
            assert task_reward.item() == pytest.approx(reward, rel=1e-12, abs=1e-15)
            assert not terminated
            obs = next_obs

    def test_is_success_needs_ten_steps_near_the_target(self) -> None:
        env = CartPoleSwingUpEnv(friction=0.0)
        # Exactly upright at rest: an equilibrium that the integrator keeps to ~1e-15.
        env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
        flags = [env.step(np.zeros(1))[4]["is_success"] for _ in range(12)]
        assert flags == [False] * 9 + [True] * 3
        # A single step just outside the radius resets the count ...
        env.state = np.array([0.105, 0.0, np.pi, 0.0])  # tip 0.105 m off
        assert not env.step(np.zeros(1))[4]["is_success"]
        # ... one just inside counts.
        env.state = np.array([0.095, 0.0, np.pi, 0.0])
        flags = [env.step(np.zeros(1))[4]["is_success"] for _ in range(10)]
        assert flags == [False] * 9 + [True]
        # reset() clears the history.
        _, info = env.reset(options={"state": [0.0, 0.0, np.pi, 0.0]})
        assert not info["is_success"]
        assert not env.step(np.zeros(1))[4]["is_success"]

    def test_is_success_matches_window_rule_on_rollout(self) -> None:
        env = CartPoleSwingUpEnv()
        # Just off upright: the tip stays near the target for a while, then the pole falls.
        env.reset(options={"state": [0.0, 0.0, np.pi - 1e-6, 0.0]})
        distances, flags = [], []
        for _ in range(40):
            _, _, _, _, info = env.step(np.zeros(1))
            distances.append(info["tip_distance"])
            flags.append(info["is_success"])
        expected = [t >= 9 and max(distances[t - 9 : t + 1]) < 0.1 for t in range(40)]
        assert flags == expected
        assert any(expected) and not all(expected[9:])


class TestApi:
    def test_registered_spaces_and_time_limit(self) -> None:
        env = gym.make("mbrl/CartPoleSwingUp-v0")
        assert env.spec.max_episode_steps == 40
        space = env.action_space
        assert space.shape == (1,) and space.dtype == np.float32
        assert space.low[0] == -10.0 and space.high[0] == 10.0
        assert env.observation_space.shape == (4,) and env.observation_space.dtype == np.float64
        assert env.unwrapped.render_mode is None
        env.reset(seed=0)
        for t in range(40):
            obs, _, terminated, truncated, _ = env.step(space.sample())
            assert env.observation_space.contains(obs)
            assert not terminated and truncated == (t == 39)

    def test_actions_are_clipped_and_checked(self) -> None:
        envs = [CartPoleSwingUpEnv() for _ in range(2)]
        for env in envs:
            env.reset(seed=0)
        for _ in range(5):
            big, clipped = envs[0].step(np.array([50.0]))[0], envs[1].step(np.array([10.0]))[0]
            np.testing.assert_array_equal(big, clipped)
        with pytest.raises(ValueError, match="shape"):
            envs[0].step(np.zeros(2))
        with pytest.raises(ValueError, match="finite"):
            envs[0].step(np.array([np.nan]))
        with pytest.raises(ValueError, match="render_mode"):
            CartPoleSwingUpEnv(render_mode="human")
        with pytest.raises(ValueError, match="state"):
            envs[0].reset(options={"state": [0.0, 0.0]})

    def test_seeding_is_reproducible(self) -> None:
        def run(seed: int) -> np.ndarray:
            env = gym.make("mbrl/CartPoleSwingUp-v0")
            env.action_space.seed(seed)
            obs = [env.reset(seed=seed)[0]]
            obs += [env.step(env.action_space.sample())[0] for _ in range(10)]
            obs.append(env.reset()[0])  # unseeded reset continues the seeded stream
            return np.stack(obs)

        np.testing.assert_array_equal(run(7), run(7))
        assert not np.allclose(run(7), run(8))

    def test_starts_hanging_down_with_pilco_noise(self) -> None:
        env = CartPoleSwingUpEnv()
        starts = np.stack([env.reset(seed=i)[0] for i in range(400)])
        np.testing.assert_allclose(starts.mean(0), 0.0, atol=0.025)
        np.testing.assert_allclose(starts.std(0), 0.1, atol=0.015)
        # Hanging down: the tip is ~2 l = 1 m from the upright target, reward ~exp(-8).
        assert (env.tip_distance(starts) > 0.9).all()
