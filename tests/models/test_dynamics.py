"""DynamicsModel: real-env one-step accuracy, propagation semantics, normalisation, save/load."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.envs import Task, get_task, make_env
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.models.metrics import calibration, evaluate_dynamics, open_loop_error

SMALL = {"num_members": 4, "num_elites": 3, "hidden_sizes": (64, 64)}


def _collect(env_id: str, steps: int, seed: int) -> dict[str, torch.Tensor]:
    """Random-action transitions; ``episode_start`` marks rows that begin an episode."""
    env = make_env(env_id, seed=seed)
    env.action_space.seed(seed)
    obs, _ = env.reset()
    rows: dict[str, list] = {"obs": [], "action": [], "next_obs": [], "reward": [], "start": []}
    start = True
    for _ in range(steps):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        for k, v in zip(rows, (obs, action, next_obs, reward, start)):
            rows[k].append(np.asarray(v, dtype=np.float32))
        start = False
        obs = next_obs
        if terminated or truncated:
            obs, _ = env.reset()
            start = True
    env.close()
    return {k: torch.as_tensor(np.stack(v)) for k, v in rows.items()}


@pytest.fixture(scope="module", params=["Pendulum-v1", "InvertedPendulum-v5"])
def fitted(request: pytest.FixtureRequest) -> dict[str, object]:
    env_id = request.param
    task = get_task(env_id)
    data = _collect(env_id, 2000, seed=0)
    test = _collect(env_id, 400, seed=1)
    model = DynamicsModel(
        task.obs_dim,
        task.action_dim,
        task=task,
        learn_reward=True,
        seed=0,
        trainer_kwargs={"max_epochs": 150},
        **SMALL,
    )
    report = model.fit(data["obs"], data["action"], data["next_obs"], data["reward"])
    return {"env_id": env_id, "task": task, "model": model, "report": report, "test": test}


def _toy_model(seed: int = 0, **kwargs: object) -> DynamicsModel:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(400, 3, generator=g)
    act = torch.rand(400, 1, generator=g) * 2 - 1
    next_obs = obs + 0.1 * torch.cat([act, obs[:, :1], obs[:, 2:] * act], -1)
    model = DynamicsModel(
        3,
        1,
        num_members=4,
        num_elites=3,
        hidden_sizes=(16,),
        seed=seed,
        trainer_kwargs={"max_epochs": 5, "min_steps": 0},
        **kwargs,
    )
    model.fit(obs, act, next_obs + 0.01 * torch.randn(400, 3, generator=g), obs[:, 0])
    return model


class TestRealTransitions:
    def test_one_step_error_far_below_zero_delta(self, fitted) -> None:
        model, test = fitted["model"], fitted["test"]
        metrics = evaluate_dynamics(
            model, test["obs"], test["action"], test["next_obs"], test["reward"]
        )
        assert metrics["mse"] < 0.05 * metrics["zero_delta_mse"], metrics
        if fitted["env_id"] == "Pendulum-v1":
            # InvertedPendulum's reward is a 0/1 step of the next angle; Pendulum's is smooth.
            assert metrics["reward_mse"] < 0.1 * float(test["reward"].var()), metrics
        assert 0.75 < metrics["coverage_90"] <= 1.0, metrics
        assert fitted["report"].holdout_mse < 0.5  # standardised units, reward dim included

    def test_open_loop_error_grows_with_horizon(self, fitted) -> None:
        model, test = fitted["model"], fitted["test"]
        # Windows of 8 steps that stay inside one episode.
        horizon = 8
        starts = [
            i
            for i in range(0, test["obs"].shape[0] - horizon, 4)
            if not test["start"][i + 1 : i + horizon].any()
        ][:16]
        assert len(starts) >= 4
        obs = torch.stack(
            [
                torch.cat([test["obs"][i : i + horizon], test["next_obs"][i + horizon - 1][None]])
                for i in starts
            ]
        )
        actions = torch.stack([test["action"][i : i + horizon] for i in starts])
        err = open_loop_error(model, obs, actions, num_particles=10)
        assert err.rmse.shape == (horizon,)
        assert err.rmse[0] < 0.25 * err.zero_delta_rmse[0]
        assert err.rmse[-1] > err.rmse[0]
        assert (err.rmse < err.zero_delta_rmse).all()


class TestPropagation:
    def test_tsinf_keeps_and_ts1_resamples_members(self) -> None:
        model = _toy_model()
        obs, act = torch.zeros(50, 6, 3), torch.zeros(50, 6, 1)
        member = model.sample_members((50, 6))
        elites = set(model.elite_indices.tolist())
        assert set(member.unique().tolist()) == elites
        _, _, kept = model.sample(obs, act, member, propagation="tsinf")
        assert torch.equal(kept, member)
        _, _, fresh = model.sample(obs, act, member, propagation="ts1")
        assert fresh.shape == member.shape and not torch.equal(fresh, member)
        assert set(fresh.unique().tolist()) == elites

    def test_grouped_sampling_matches_each_member(self) -> None:
        model = _toy_model(learn_reward=True)
        g = torch.Generator().manual_seed(1)
        obs, act = torch.randn(40, 3, generator=g), torch.rand(40, 1, generator=g)
        member = model.sample_members((40,), generator=g)
        nxt, reward, _ = model.sample(obs, act, member, deterministic=True)
        pred = model.predict(obs, act)
        slot = {int(e): i for i, e in enumerate(model.elite_indices)}
        expected = torch.stack(
            [pred.member_next_obs_mean[slot[int(m)], b] for b, m in enumerate(member)]
        )
        torch.testing.assert_close(nxt, expected)
        assert reward is not None and reward.shape == (40,)

    def test_expectation_is_mixture_mean(self) -> None:
        model = _toy_model()
        obs, act = torch.randn(30, 3), torch.rand(30, 1)
        a, _, _ = model.sample(obs, act, propagation="expectation")
        b, _, _ = model.sample(obs, act, propagation="expectation")
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(a, model.predict(obs, act).next_obs_mean)

    def test_elite_mean_step_mean_and_disagreement(self) -> None:
        model = _toy_model(learn_reward=True)
        g = torch.Generator().manual_seed(2)
        obs, act = torch.randn(6, 5, 3, generator=g), torch.rand(6, 5, 1, generator=g)
        nxt, reward, spread = model.elite_mean_step(obs, act)
        assert nxt.shape == (6, 5, 3) and reward.shape == (6, 5) and spread.shape == (6, 5)
        # reference: each elite member on its own (a Python loop over the members), its
        # next-obs and reward means in env units, then their plain average and spread
        flat_obs, flat_act = obs.reshape(30, 3), act.reshape(30, 1)
        means, _ = model.ensemble(model._norm_inputs(flat_obs, flat_act))  # [E, 30, 4]
        elites = [int(e) for e in model.elite_indices]
        members = [means[e] * model.target_std + model.target_mean for e in elites]
        next_ref = sum(flat_obs + m[:, :3] for m in members) / len(members)
        reward_ref = sum(m[:, 3] for m in members) / len(members)
        torch.testing.assert_close(nxt.reshape(30, 3), next_ref)
        torch.testing.assert_close(reward.reshape(30), reward_ref)
        # disagreement: per obs dim, the members' population variance in units of that dim's
        # training std, averaged over the dims, square-rooted
        spread_ref = torch.zeros(30)
        for j in range(3):
            units = [m[:, j] / model.target_std[j] for m in members]
            centre = sum(units) / len(units)
            spread_ref += sum((u - centre) ** 2 for u in units) / len(units) / 3
        torch.testing.assert_close(spread.reshape(30), spread_ref.sqrt())
        # and the mean agrees with predict()'s elite mixture mean
        pred = model.predict(flat_obs, flat_act)
        torch.testing.assert_close(nxt.reshape(30, 3), pred.next_obs_mean)
        # far outside the training inputs the elites disagree much more than inside them
        _, _, far = model.elite_mean_step(torch.full((1, 3), 8.0), torch.ones(1, 1))
        assert far.item() > 5 * spread.median().item()

    def test_sampling_noise_matches_aleatoric_variance(self) -> None:
        model = _toy_model()
        obs, act = torch.zeros(20000, 3), torch.zeros(20000, 1)
        member = torch.full((20000,), int(model.elite_indices[0]))
        nxt, _, _ = model.sample(obs, act, member)
        pred = model.predict(obs[:1], act[:1])
        var_member = (
            pred.member_next_obs_mean.new_tensor(0.0)
            + model.ensemble(model._norm_inputs(obs[:1], act[:1]))[1][int(member[0])].exp()
            * model.target_std.pow(2)
        )[0, :3]
        torch.testing.assert_close(nxt.var(0), var_member, rtol=0.06, atol=1e-7)

    def test_bf16_sampling_close_to_fp32(self) -> None:
        model = _toy_model()
        obs, act = torch.randn(300, 3), torch.rand(300, 1)
        member = model.sample_members((300,))
        full, _, _ = model.sample(obs, act, member, deterministic=True)
        model.sample_dtype = torch.bfloat16
        low, _, _ = model.sample(obs, act, member, deterministic=True)
        assert low.dtype == torch.float32
        err = (full - low).abs().max(0).values
        assert (err < 0.05 * model.target_std).all(), (err, model.target_std)
        assert (err > 0).any()  # really ran in bf16

    def test_caller_autocast_is_not_disabled(self) -> None:
        # Without sample_dtype the model opens no precision region of its own, so a caller's
        # torch.autocast reaches the ensemble (it used to be silently switched off).
        model = _toy_model()
        obs, act = torch.randn(300, 3), torch.rand(300, 1)
        member = model.sample_members((300,))
        full, _, _ = model.sample(obs, act, member, deterministic=True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low, _, _ = model.sample(obs, act, member, deterministic=True)
        assert low.dtype == torch.float32
        err = (full - low).abs().max(0).values
        assert (err < 0.05 * model.target_std).all(), (err, model.target_std)
        assert (err > 0).any()

    def test_same_generator_same_samples(self) -> None:
        model = _toy_model()
        obs, act = torch.randn(10, 4, 3), torch.rand(10, 4, 1)
        out = [
            model.sample(obs, act, propagation="ts1", generator=torch.Generator().manual_seed(3))
            for _ in range(2)
        ]
        assert torch.equal(out[0][0], out[1][0]) and torch.equal(out[0][2], out[1][2])


class TestDynamicsModel:
    def test_obs_preprocess_and_normalisation_refit(self) -> None:
        task = Task("toy-angle", 2, 1, lambda o, a, n: -(n**2).sum(-1), angle_dims=(0,))
        model = DynamicsModel(
            2,
            1,
            task=task,
            num_members=2,
            num_elites=2,
            hidden_sizes=(8,),
            seed=0,
            trainer_kwargs={"max_epochs": 1, "min_steps": 0},
        )
        assert model.ensemble.in_features == 3 + 1  # x, sin, cos, action
        obs, act = torch.randn(100, 2), torch.randn(100, 1)
        model.fit(obs, act, obs + 0.1)
        first = model.input_mean.clone()
        model.fit(obs * 5 + 3, act, obs * 5 + 3.2)
        assert not torch.allclose(first, model.input_mean)
        # The angle column enters as (sin, cos), so its stats are those of sin/cos.
        pre = task.obs_preprocess(obs * 5 + 3)
        torch.testing.assert_close(model.input_mean[:3], pre.mean(0))
        torch.testing.assert_close(model.target_mean[:2], torch.full((2,), 0.2), atol=1e-5, rtol=0)
        assert {"input_mean", "input_std", "target_mean", "target_std"} <= set(model.state_dict())

    def test_save_load_predicts_identically(self, tmp_path) -> None:
        model = _toy_model(learn_reward=True)
        torch.save(model.state_dict(), tmp_path / "dyn.pt")
        fresh = DynamicsModel(
            3, 1, num_members=4, num_elites=3, hidden_sizes=(16,), seed=7, learn_reward=True
        )
        fresh.load_state_dict(torch.load(tmp_path / "dyn.pt"))
        obs, act = torch.randn(25, 3), torch.rand(25, 1)
        p, q = model.predict(obs, act), fresh.predict(obs, act)
        assert torch.equal(p.next_obs_mean, q.next_obs_mean)
        assert torch.equal(p.epistemic_var, q.epistemic_var)
        assert torch.equal(p.reward_mean, q.reward_mean)
        g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
        s1 = model.sample(obs, act, propagation="ts1", generator=g1)
        s2 = fresh.sample(obs, act, propagation="ts1", generator=g2)
        assert torch.equal(s1[0], s2[0]) and torch.equal(s1[1], s2[1])

    def test_explicit_holdout(self) -> None:
        model = DynamicsModel(
            3,
            1,
            num_members=2,
            num_elites=1,
            hidden_sizes=(8,),
            seed=0,
            trainer_kwargs={"max_epochs": 2, "min_steps": 0},
        )
        obs, act = torch.randn(120, 3), torch.randn(120, 1)
        report = model.fit(
            obs[:100], act[:100], obs[:100] * 0.9, holdout=(obs[100:], act[100:], obs[100:] * 0.9)
        )
        assert report.num_train == 100 and report.num_holdout == 20
        with pytest.raises(ValueError, match="holdout="):
            model.fit(obs, act, obs, holdout_inputs=obs)

    def test_same_seed_same_weights(self) -> None:
        a, b = _toy_model(seed=2), _toy_model(seed=2)
        for k, v in a.state_dict().items():
            assert torch.equal(v, b.state_dict()[k]), k

    def test_bad_input_raises(self) -> None:
        model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,), seed=0)
        obs, act = torch.randn(20, 3), torch.randn(20, 1)
        bad = obs.clone()
        bad[4, 0] = float("nan")
        with pytest.raises(ValueError, match="obs contains NaN or inf"):
            model.fit(bad, act, obs)
        with pytest.raises(ValueError, match="next_obs contains NaN"):
            model.fit(obs, act, bad)
        with pytest.raises(ValueError, match=r"obs \[\.\.\., 3\]"):
            model.fit(torch.randn(20, 4), act, torch.randn(20, 4))
        with pytest.raises(ValueError, match="same leading dims"):
            model.sample(torch.randn(5, 3), torch.randn(6, 1))
        with pytest.raises(ValueError, match="propagation must be one of"):
            model.sample(obs, act, propagation="ts2")
        with pytest.raises(ValueError, match="pass reward"):
            DynamicsModel(3, 1, hidden_sizes=(4,), learn_reward=True).fit(obs, act, obs)
        with pytest.raises(ValueError, match="member must have the leading shape"):
            model.sample(obs, act, torch.zeros(3, dtype=torch.long))

    def test_tensordict_module(self) -> None:
        model = _toy_model(learn_reward=True)
        module = model.as_tensordict_module("tsinf")
        assert module.in_keys == ["observation", "action", "member"]
        td = TensorDict(
            {
                "observation": torch.zeros(7, 3),
                "action": torch.zeros(7, 1),
                "member": model.sample_members((7,)),
            },
            batch_size=[7],
        )
        out = module(td)
        assert out["next", "observation"].shape == (7, 3)
        assert out["next", "reward"].shape == (7, 1)
        assert torch.equal(out["next", "member"], td["member"])

    def test_device(self, device: torch.device) -> None:
        model = DynamicsModel(
            3,
            1,
            num_members=2,
            num_elites=2,
            hidden_sizes=(8,),
            device=device,
            seed=0,
            trainer_kwargs={"max_epochs": 1, "min_steps": 0},
        )
        obs = torch.randn(50, 3, device=device)
        act = torch.randn(50, 1, device=device)
        model.fit(obs, act, obs)
        nxt, _, member = model.sample(obs, act)
        assert nxt.device.type == device.type and member.device.type == device.type


def test_calibration_flags_overconfidence() -> None:
    g = torch.Generator().manual_seed(0)
    y = torch.randn(5000, 2, generator=g)
    good = calibration(torch.zeros(5000, 2), torch.ones(5000, 2), y)
    over = calibration(torch.zeros(5000, 2), torch.full((5000, 2), 0.25), y)
    assert abs(good["coverage_50"] - 0.5) < 0.03 and good["calibration_error"] < 0.02
    assert over["coverage_90"] < 0.7 and over["calibration_error"] > 0.15


class TestDynamicsModelReliability:
    """Issue 16: safe files, non-finite outputs refused, degenerate fits refused or flagged."""

    def test_save_load_file_round_trip(self, tmp_path) -> None:
        task = get_task("InvertedPendulum-v5")
        model = DynamicsModel(4, 1, task=task, num_members=3, num_elites=2, hidden_sizes=(16,),
                              seed=4, learn_reward=True,
                              trainer_kwargs={"max_epochs": 3, "min_steps": 0})
        obs, act = torch.randn(60, 4), torch.randn(60, 1)
        model.fit(obs, act, obs + 0.1, obs[:, 0])
        path = model.save(tmp_path / "dyn.pt")
        torch.load(path, weights_only=True)  # plain tensors and containers only
        with pytest.raises(ValueError, match=r"task=torchrl_mbrl\.envs\.get_task"):
            DynamicsModel.load(path)
        loaded = DynamicsModel.load(path, task=task)
        assert torch.equal(loaded.elite_indices, model.elite_indices)
        p, q = model.predict(obs, act), loaded.predict(obs, act)
        assert torch.equal(p.next_obs_mean, q.next_obs_mean)
        assert torch.equal(p.reward_mean, q.reward_mean)
        # the sampling and trainer generators continue where the saved model's were
        assert torch.equal(model.sample(obs, act)[0], loaded.sample(obs, act)[0])
        r1 = model.fit(obs, act, obs + 0.1, obs[:, 0])
        r2 = loaded.fit(obs, act, obs + 0.1, obs[:, 0])
        assert r1.holdout_nll == r2.holdout_nll

    def test_nonfinite_weights_refused_naming_the_cause(self) -> None:
        model = _toy_model()
        obs, act = torch.randn(8, 3), torch.rand(8, 1)
        with torch.no_grad():
            model.ensemble.layers[0].weight.fill_(float("nan"))
        for propagation in ("tsinf", "ts1", "expectation"):
            with pytest.raises(NonFiniteError, match="non-finite weights"):
                model.sample(obs, act, propagation=propagation)
        with pytest.raises(NonFiniteError, match=r"predict .*non-finite weights"):
            model.predict(obs, act)
        # a caller that cuts non-finite rows itself (MBPO branches) opts out explicitly
        out, _, _ = model.sample(obs, act, allow_nonfinite=True)
        assert not torch.isfinite(out).all()

    def test_nonfinite_input_named(self) -> None:
        model = _toy_model()
        obs = torch.randn(8, 3)
        obs[2, 1] = float("inf")
        with pytest.raises(NonFiniteError, match="inputs"):
            model.sample(obs, torch.rand(8, 1))

    def test_degenerate_fits(self) -> None:
        model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,), seed=0,
                              trainer_kwargs={"max_epochs": 2, "min_steps": 0})
        obs, act = torch.randn(30, 3), torch.randn(30, 1)
        with pytest.raises(ValueError, match="at least 2 transitions, got 0"):
            model.fit(obs[:0], act[:0], obs[:0])
        with pytest.raises(ValueError, match="max_epochs must be >= 0"):
            model.fit(obs, act, obs, max_epochs=-1)
        with pytest.raises(ValueError, match="max_epochs must be >= 0"):
            model.trainer.fit(torch.cat([obs, act], -1), obs, max_epochs=-1)
        with pytest.raises(NonFiniteError, match="obs contains NaN"):
            model.fit(torch.full((30, 3), float("nan")), act, obs)

    def test_inf_holdout_nll_warns(self) -> None:
        model = DynamicsModel(3, 1, num_members=2, num_elites=2, hidden_sizes=(8,), seed=0,
                              trainer_kwargs={"max_epochs": 2, "min_steps": 0})
        obs, act = torch.randn(40, 3), torch.randn(40, 1)
        far = obs[:5].clone()
        far[0, 0] = 1e30  # a glitch in the holdout rows
        with pytest.warns(RuntimeWarning, match="not finite.*1e\\+30"):
            report = model.fit(obs, act, obs + 0.1, holdout=(far, act[:5], far + 0.1))
        assert not np.isfinite(report.holdout_nll)
