"""The fused SAC update is SB3's ``SAC.train``: same state, same minibatches, same parameters."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch as th
from stable_baselines3 import SAC

from sb3_mbrl.sac_update import FusedSACUpdate

STEPS = 30


def _filled(seed: int = 0, env_id: str = "Hopper-v5", **kwargs: Any) -> SAC:
    """A SAC model with 600 random transitions in its buffer (ready to update)."""
    kwargs.setdefault("policy_kwargs", dict(net_arch=[64, 64]))
    model = SAC("MlpPolicy", env_id, learning_starts=0, batch_size=64, seed=seed, **kwargs)
    env = model.env
    rng = np.random.default_rng(seed)
    obs = env.reset()
    for _ in range(600):
        action = rng.uniform(-1, 1, size=(1, *env.action_space.shape)).astype(np.float32)
        next_obs, reward, done, infos = env.step(action)
        model.replay_buffer.add(obs, next_obs, action, reward, done, infos)
        obs = next_obs
    model._setup_learn(1, None)
    return model


def _state(model: SAC) -> dict[str, th.Tensor]:
    out = {f"policy.{k}": v.detach().clone() for k, v in model.policy.state_dict().items()}
    if model.log_ent_coef is not None:
        out["log_ent_coef"] = model.log_ent_coef.detach().clone()
    return out


def _both(steps: int = STEPS, **kwargs: Any) -> tuple[SAC, SAC, dict[str, float]]:
    """SB3's train and the fused run from one state on the same minibatches and draws."""
    reference, fused = _filled(**kwargs), _filled(**kwargs)
    for a, b in zip(_state(reference).values(), _state(fused).values()):
        assert th.equal(a, b)
    np.random.seed(1)  # noqa: NPY002 (SB3's buffers sample from numpy's global generator)
    th.manual_seed(2)
    reference.train(gradient_steps=steps, batch_size=64)
    np.random.seed(1)  # noqa: NPY002
    th.manual_seed(2)
    update = FusedSACUpdate(fused)
    logs = update.run(lambda: fused.replay_buffer.sample(64), steps)
    return reference, fused, logs


def _assert_same_parameters(reference: SAC, fused: SAC) -> None:
    ref, new = _state(reference), _state(fused)
    assert ref.keys() == new.keys()
    for key in ref:
        th.testing.assert_close(new[key], ref[key], rtol=1e-4, atol=2e-5, msg=key)


class TestSameMathAsSB3:
    def test_learned_entropy_coefficient(self) -> None:
        reference, fused, logs = _both()
        _assert_same_parameters(reference, fused)
        moved = (_state(fused)["log_ent_coef"] - _state(_filled())["log_ent_coef"]).abs()
        assert float(moved) > 1e-3  # the update did move it
        values = reference.logger.name_to_value
        for key in ("ent_coef", "actor_loss", "critic_loss", "ent_coef_loss"):
            assert logs[key] == pytest.approx(values[f"train/{key}"], rel=1e-4, abs=1e-5), key

    def test_fixed_entropy_coefficient_three_critics_slow_targets(self) -> None:
        reference, fused, logs = _both(
            ent_coef=0.1, target_update_interval=2,
            policy_kwargs=dict(net_arch=[32, 32], n_critics=3),
        )  # fmt: skip
        _assert_same_parameters(reference, fused)
        assert "ent_coef_loss" not in logs and logs["ent_coef"] == pytest.approx(0.1)

    def test_other_activation_three_layers(self) -> None:
        reference, fused, _ = _both(
            policy_kwargs=dict(net_arch=[16, 16, 16], activation_fn=th.nn.Tanh)
        )
        _assert_same_parameters(reference, fused)

    def test_optimizer_state_is_sb3s(self) -> None:
        # the fused kernels run on SB3's optimiser objects: their state carries over
        reference, fused, _ = _both(steps=5)
        for name in ("actor", "critic"):
            ref = getattr(reference, name).optimizer.state_dict()["state"]
            new = getattr(fused, name).optimizer.state_dict()["state"]
            assert ref.keys() == new.keys()
            for k in ref:
                th.testing.assert_close(new[k]["exp_avg_sq"], ref[k]["exp_avg_sq"],
                                        rtol=1e-3, atol=1e-9)  # fmt: skip

    def test_a_broken_step_is_caught(self) -> None:
        # the comparison can fail: skipping the Polyak update diverges the targets
        reference, fused = _filled(), _filled()
        np.random.seed(1)  # noqa: NPY002
        th.manual_seed(2)
        reference.train(gradient_steps=STEPS, batch_size=64)
        np.random.seed(1)  # noqa: NPY002
        th.manual_seed(2)
        fused.tau = 0.0
        FusedSACUpdate(fused).run(lambda: fused.replay_buffer.sample(64), STEPS)
        with pytest.raises(AssertionError, match=r"policy\.critic"):
            _assert_same_parameters(reference, fused)


class TestScope:
    def test_gsde_is_left_to_sb3(self) -> None:
        model = SAC("MlpPolicy", "Pendulum-v1", use_sde=True)
        assert FusedSACUpdate.unsupported(model) == "gSDE (use_sde=True)"
        with pytest.raises(ValueError, match="does not apply: gSDE"):
            FusedSACUpdate(model)

    def test_dict_observations(self) -> None:
        env = gym.wrappers.TransformObservation(
            gym.make("Pendulum-v1"), lambda o: {"a": o[:2], "b": o[2:]},
            gym.spaces.Dict({"a": gym.spaces.Box(-1, 1, (2,)), "b": gym.spaces.Box(-8, 8, (1,))}),
        )  # fmt: skip
        model = SAC("MultiInputPolicy", env, policy_kwargs=dict(net_arch=[8]))
        assert FusedSACUpdate.unsupported(model) is None


class TestEagerAndChoice:
    def test_eager_step_is_sb3s_bit_for_bit(self) -> None:
        from sb3_mbrl.sac_update import EagerSACUpdate

        reference, eager = _filled(), _filled()
        np.random.seed(1)  # noqa: NPY002
        th.manual_seed(2)
        reference.train(gradient_steps=10, batch_size=64)
        np.random.seed(1)  # noqa: NPY002
        th.manual_seed(2)
        EagerSACUpdate(eager).run(lambda: eager.replay_buffer.sample(64), 10)
        for key, value in _state(reference).items():
            assert th.equal(_state(eager)[key], value), key

    def test_mbpo_picks_the_fused_step_where_it_applies(self) -> None:
        from test_mbpo import tiny

        from sb3_mbrl import MBPO
        from sb3_mbrl.sac_update import EagerSACUpdate

        assert type(MBPO("MlpPolicy", "Pendulum-v1", **tiny())._sac_update()) is FusedSACUpdate
        off = MBPO("MlpPolicy", "Pendulum-v1", **tiny(fused_update=False))
        assert type(off._sac_update()) is EagerSACUpdate
        sde = MBPO("MlpPolicy", "Pendulum-v1", use_sde=True, **tiny())
        assert type(sde._sac_update()) is EagerSACUpdate
