"""Tests for torchrl_mbrl.planners: particle objectives, CEM/iCEM and the PETS planner."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.envs import get_task
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import (
    CEMOptimizer,
    ICEMOptimizer,
    ParticleObjective,
    PETSPlanner,
    colored_noise,
    truncated_normal,
)


# --------------------------------------------------------------------------------------------
# A known linear system with an exact "model": x' = A x + B u, r = -(x'Qx' + u'Ru).
class LinearModelEnv(ModelBasedEnvBase):
    """Exact linear-quadratic model env exposing the ModelEnv planning interface."""

    def __init__(self, A, B, Q, R, low, high, device="cpu", terminate_after=None, nan_above=None):
        world_model = TensorDictModule(
            torch.nn.Identity(), in_keys=["observation"], out_keys=["observation"]
        )
        super().__init__(world_model, device=device)
        f = {"dtype": torch.float32, "device": device}
        self.A, self.B, self.Q, self.R = (torch.as_tensor(m, **f) for m in (A, B, Q, R))
        o, a = self.B.shape
        self.observation_spec = Composite(observation=Unbounded((o,), device=device))
        self.action_spec = Bounded(low, high, (a,), device=device)
        self.reward_spec = Unbounded((1,), device=device)
        self.terminate_after = terminate_after  # terminated after this many model steps
        self.nan_above = nan_above  # reward NaN when the first action coordinate exceeds it
        self.calls: list[dict] = []
        self.t = 0

    @property
    def elite_ids(self):
        return torch.zeros(1, dtype=torch.long)

    def step_tensors(self, obs, action, member, done=None, *, propagation=None, dtype=None):
        self.calls.append({"member": member.clone(), "action": action.clone()})
        nxt = obs @ self.A.T + action @ self.B.T
        reward = -((nxt @ self.Q) * nxt).sum(-1) - ((action @ self.R) * action).sum(-1)
        if self.nan_above is not None:
            reward = torch.where(action[:, 0] > self.nan_above, torch.nan, reward)
        term = torch.zeros(reward.shape, dtype=torch.bool, device=obs.device)
        if self.terminate_after is not None:
            # step index within one rollout of the planner's score function
            self.t = self.t + 1
            term = term | (self.t >= self.terminate_after)
        return nxt, reward, term, member

    def _reset(self, tensordict=None, **kwargs):
        return tensordict

    def _set_seed(self, seed):
        return None


def double_integrator(low=-10.0, high=10.0, **kw) -> LinearModelEnv:
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    return LinearModelEnv(A, B, np.diag([1.0, 0.1]), np.array([[0.01]]), low, high, **kw)


def finite_horizon_lqr_action(env: LinearModelEnv, x0: np.ndarray, horizon: int) -> np.ndarray:
    A, B, Q, R = (m.double().cpu().numpy() for m in (env.A, env.B, env.Q, env.R))
    P = np.zeros_like(A)
    for _ in range(horizon):  # cost on x_1..x_H and u_0..u_{H-1}
        Pt = Q + P
        K = np.linalg.solve(R + B.T @ Pt @ B, B.T @ Pt @ A)
        P = A.T @ Pt @ A - A.T @ Pt @ B @ K
    return -K @ x0


def small_model_env(task_id="InvertedPendulum-v5", members=4, seed=0, propagation="tsinf"):
    task = get_task(task_id)
    model = DynamicsModel(
        task.obs_dim, task.action_dim, task=task, num_members=members, num_elites=members,
        hidden_sizes=(16,), seed=seed,
    )
    return ModelEnv(model, task, action_low=-3.0, action_high=3.0, propagation=propagation,
                    seed=seed)


# --------------------------------------------------------------------------------------------
class TestParticleObjective:
    # P = 4 particle returns of three candidates: safe, medium, risky.
    RETURNS = torch.tensor(
        [[5.0, 5.0, 5.0, 5.0], [3.0, 6.0, 6.0, 9.0], [-10.0, 10.0, 10.0, 20.0]]
    )

    @pytest.mark.parametrize(
        "kind, kwargs, order",
        [
            ("mean", {}, [2, 1, 0]),  # risk-neutral: highest mean first
            ("mean_std", {"risk_coef": 1.0}, [0, 1, 2]),
            ("mean_std", {"risk_coef": -1.0}, [2, 1, 0]),  # risk-seeking
            ("cvar", {"cvar_level": 0.5}, [0, 1, 2]),
            ("worst", {}, [0, 1, 2]),
        ],
    )
    def test_ranks_constructed_returns(self, kind, kwargs, order):
        scores = ParticleObjective(kind, **kwargs)(self.RETURNS)
        assert scores.argsort(descending=True).tolist() == order

    def test_values(self):
        r = self.RETURNS
        # hand-worked: means 5, 6, 7.5; population stds 0, sqrt(18/4), sqrt(475/4)
        torch.testing.assert_close(ParticleObjective("mean")(r), torch.tensor([5.0, 6.0, 7.5]))
        torch.testing.assert_close(
            ParticleObjective("mean_std", risk_coef=1.0)(r),
            torch.tensor([5.0, 6.0 - 4.5**0.5, 7.5 - 118.75**0.5]),
        )
        torch.testing.assert_close(  # [1, 3]: mean 2, std 1; [0, 4]: mean 2, std 2
            ParticleObjective("mean_std", risk_coef=0.5)(torch.tensor([[1.0, 3.0], [0.0, 4.0]])),
            torch.tensor([1.5, 1.0]),
        )
        # cvar: the mean of the worst ceil(level * 4) returns
        torch.testing.assert_close(
            ParticleObjective("cvar", cvar_level=0.5)(r), torch.tensor([5.0, 4.5, 0.0])
        )
        torch.testing.assert_close(
            ParticleObjective("cvar", cvar_level=0.25)(r), torch.tensor([5.0, 3.0, -10.0])
        )
        torch.testing.assert_close(  # ceil(0.3 * 4) = 2
            ParticleObjective("cvar", cvar_level=0.3)(r), torch.tensor([5.0, 4.5, 0.0])
        )
        torch.testing.assert_close(ParticleObjective("worst")(r), torch.tensor([5.0, 3.0, -10.0]))
        torch.testing.assert_close(
            ParticleObjective("cvar", cvar_level=1.0)(r), ParticleObjective("mean")(r)
        )

    @pytest.mark.parametrize("kind, kwargs", [
        ("mean", {}), ("mean_std", {"risk_coef": 0.7}), ("mean_std", {"risk_coef": -1.3}),
        ("cvar", {"cvar_level": 0.2}), ("cvar", {"cvar_level": 0.65}), ("worst", {}),
    ])
    def test_values_match_a_plain_python_loop(self, kind, kwargs):
        import statistics

        returns = torch.randn(3, 5, 7, generator=torch.Generator().manual_seed(0),
                              dtype=torch.float64)  # [B, N, P]

        def reference(row: list[float]) -> float:
            if kind == "mean":
                return statistics.fmean(row)
            if kind == "mean_std":
                return statistics.fmean(row) - kwargs["risk_coef"] * statistics.pstdev(row)
            if kind == "cvar":
                tail = sorted(row)[: max(1, math.ceil(kwargs["cvar_level"] * len(row) - 1e-9))]
                return statistics.fmean(tail)
            return min(row)

        expected = [[reference(row) for row in cand] for cand in returns.tolist()]
        torch.testing.assert_close(ParticleObjective(kind, **kwargs)(returns),
                                   torch.tensor(expected, dtype=torch.float64))

    def test_epistemic_penalty_and_bonus(self):
        # same mean; candidate 0's two members disagree (member means 1 and 9), 1's agree.
        r = torch.tensor([[1.0, 1.0, 9.0, 9.0], [5.0, 5.0, 5.0, 5.0]])
        members = torch.tensor([0, 0, 1, 1])
        pen = ParticleObjective("mean", epistemic_coef=-1.0)(r, members)
        bonus = ParticleObjective("mean", epistemic_coef=1.0)(r, members)
        torch.testing.assert_close(pen, torch.tensor([1.0, 5.0]))
        torch.testing.assert_close(bonus, torch.tensor([9.0, 5.0]))
        with pytest.raises(ValueError, match="member"):
            ParticleObjective("mean", epistemic_coef=1.0)(r)

    @pytest.mark.parametrize("kind", ["mean", "mean_std", "cvar", "worst"])
    @pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
    def test_non_finite_ranks_last(self, kind, bad):
        r = torch.tensor([[bad, 100.0, 100.0, 100.0], [-50.0, -50.0, -50.0, -50.0]])
        scores = ParticleObjective(kind)(r)
        assert scores[0] == -math.inf and torch.isfinite(scores[1])
        assert scores.argmax() == 1

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="objective"):
            ParticleObjective("median")
        with pytest.raises(ValueError, match="cvar_level"):
            ParticleObjective("cvar", cvar_level=0.0)


# --------------------------------------------------------------------------------------------
class TestSampling:
    @pytest.mark.parametrize("mean", [-1.0, -0.7, 0.0, 0.99, 1.0])
    @pytest.mark.parametrize("std", [1e-3, 0.3, 5.0])
    def test_truncated_normal_in_bounds(self, mean, std, device):
        g = torch.Generator(device=device).manual_seed(0)
        z = torch.randn(4000, generator=g, device=device) * 3
        x = truncated_normal(torch.tensor(mean, device=device), torch.tensor(std, device=device), z)
        assert x.dtype == torch.float32 and torch.isfinite(x).all()
        assert x.min() >= -1.0 and x.max() <= 1.0

    def test_truncated_normal_matches_normal_inside(self):
        g = torch.Generator().manual_seed(0)
        z = torch.randn(20000, generator=g)
        x = truncated_normal(torch.tensor(0.0), torch.tensor(0.1), z)
        torch.testing.assert_close(x, 0.1 * z, atol=1e-4, rtol=0)

    def test_colored_noise_unit_variance_and_correlation(self):
        g = torch.Generator().manual_seed(0)
        white = colored_noise(0.0, (5000, 15, 1), generator=g)
        red = colored_noise(2.0, (5000, 15, 1), generator=g)
        for x in (white, red):
            assert abs(float(x.var(0).mean()) - 1.0) < 0.05
        lag1 = lambda x: float((x[:, 1:] * x[:, :-1]).mean())  # noqa: E731
        assert abs(lag1(white)) < 0.05 and lag1(red) > 0.6


def quadratic(target: torch.Tensor):
    return lambda u: -((u - target) ** 2).sum(dim=(-1, -2))


class TestOptimizers:
    @pytest.mark.parametrize("cls", [CEMOptimizer, ICEMOptimizer])
    def test_finds_quadratic_optimum_in_batch(self, cls, device):
        g = torch.Generator(device=device).manual_seed(0)
        opt = cls(2, 6, num_candidates=200, top_k=20, optim_steps=6, generator=g, device=device)
        target = torch.tensor([[0.5, -0.3]], device=device).expand(6, 2)
        res = opt.optimize(quadratic(target), torch.zeros(3, 6, 2, device=device))
        assert res.solution.shape == (3, 6, 2)
        # from a start 0.5 away; iCEM spends ~2/3 of CEM's evaluations here
        assert (res.solution - target).abs().max() < (0.1 if cls is CEMOptimizer else 0.2)

    def test_top_k_one_never_nan(self):
        opt = CEMOptimizer(1, 4, num_candidates=10, top_k=1, optim_steps=4,
                           generator=torch.Generator().manual_seed(0))
        res = opt.optimize(quadratic(torch.zeros(4, 1)), torch.zeros(1, 4, 1))
        assert torch.isfinite(res.solution).all() and torch.isfinite(res.std).all()
        assert (res.std >= opt.min_std).all()

    @pytest.mark.parametrize("cls", [CEMOptimizer, ICEMOptimizer])
    def test_nan_candidates_never_win(self, cls):
        # The optimum (0.9) lies where the score is NaN; finite region is u[0, 0] <= 0.2.
        def score(u):
            s = -((u - 0.9) ** 2).sum(dim=(-1, -2))
            return torch.where(u[..., 0, 0] > 0.2, torch.nan, s)

        opt = cls(1, 3, num_candidates=100, top_k=10, optim_steps=5,
                  generator=torch.Generator().manual_seed(0))
        res = opt.optimize(score, torch.zeros(2, 3, 1))
        assert torch.isfinite(res.solution).all()
        assert (res.best[..., 0, 0] <= 0.2).all() and (res.mean[..., 0, 0] <= 0.2 + 1e-6).all()
        assert torch.isfinite(res.best_score).all()

    def test_icem_population_decay_and_carry_over(self):
        opt = ICEMOptimizer(1, 5, num_candidates=100, top_k=10, optim_steps=4,
                            keep_top_fraction=0.3, generator=torch.Generator().manual_seed(0))
        assert [opt.population(i) for i in range(4)] == [100, 80, 64, 51]
        sizes = []

        def score(u):
            sizes.append(u.shape[1])
            return -(u**2).sum(dim=(-1, -2))

        prev = torch.full((1, 10, 5, 1), 0.25)
        res = opt.optimize(score, torch.zeros(1, 5, 1), prev_top=prev)
        # carried elites (3) join every iteration; the mean joins the last one
        assert sizes == [103, 83, 67, 55] and res.num_evaluated == sum(sizes)
        shifted = opt.shift_top_candidates(res.top_candidates)
        torch.testing.assert_close(shifted[:, :, :-1], res.top_candidates[:, :, 1:])
        assert (shifted.abs() <= 1).all()

    def test_bad_arguments(self):
        with pytest.raises(ValueError, match="top_k"):
            CEMOptimizer(1, 5, num_candidates=10, top_k=11)
        with pytest.raises(ValueError, match="alpha"):
            CEMOptimizer(1, 5, alpha=1.0)
        with pytest.raises(ValueError, match="beta"):
            ICEMOptimizer(1, 5, beta=-1.0)


# --------------------------------------------------------------------------------------------
def small_planner(env, **kw) -> PETSPlanner:
    args = dict(planning_horizon=5, optim_steps=2, num_candidates=16, top_k=4, num_particles=4,
                seed=0)
    args.update(kw)
    return PETSPlanner(env, **args)


class TestPETSPlanner:
    @pytest.mark.parametrize("batch", [(), (3,), (2, 2)])
    @pytest.mark.parametrize("obs_dtype", [torch.float32, torch.float64])
    @pytest.mark.parametrize("optimizer", ["cem", "icem"])
    def test_shapes_bounds_dtypes(self, batch, obs_dtype, optimizer, device):
        env = double_integrator(low=-2.0, high=3.0, device=device)
        planner = small_planner(env, optimizer=optimizer)
        obs = torch.randn(*batch, 2, dtype=obs_dtype, device=device) * 5
        for _ in range(2):  # the second call is warm-started
            out = planner(TensorDict({"observation": obs}, batch))
            action = out["action"]
            assert action.shape == (*batch, 1) and action.dtype == torch.float32
            assert action.device.type == torch.device(device).type
            assert torch.isfinite(action).all()
            assert (action >= -2.0).all() and (action <= 3.0).all()

    @pytest.mark.parametrize("optimizer", ["cem", "icem"])
    def test_nan_model_never_emits_nan(self, optimizer):
        # From x0 = [-1, 0] the best actions are large and positive, but any action above 0.5
        # makes the model's reward NaN: the emitted action must stay <= 0.5.
        env = double_integrator(low=-2.0, high=2.0, nan_above=0.5)
        planner = small_planner(env, num_candidates=64, top_k=8, optimizer=optimizer)
        action = planner(TensorDict({"observation": torch.tensor([-1.0, 0.0])}, []))["action"]
        assert torch.isfinite(action).all() and -2.0 <= float(action) <= 0.5 + 1e-5
        if optimizer == "cem":  # the smoothed mean still moves towards the better actions
            assert float(action) > 0.0
        # every candidate NaN: refused loudly (issue 16 item 4), or the previous plan by option
        env_all_nan = double_integrator(low=-2.0, high=2.0, nan_above=-3.0)
        planner = small_planner(env_all_nan, optimizer=optimizer)
        with pytest.raises(NonFiniteError, match="every candidate"):
            planner(TensorDict({"observation": torch.tensor([1.0, 0.0])}, []))
        planner = small_planner(env_all_nan, optimizer=optimizer, on_nonfinite="previous_plan")
        with pytest.warns(RuntimeWarning, match="previous plan"):
            action = planner(TensorDict({"observation": torch.tensor([1.0, 0.0])}, []))["action"]
        assert torch.isfinite(action).all() and float(action) == 0.0  # no plan yet: the centre

    def test_done_particles_stop_accruing_reward(self):
        env = LinearModelEnv(np.eye(1), np.zeros((1, 1)), np.zeros((1, 1)), np.zeros((1, 1)),
                             -1.0, 1.0, terminate_after=3)
        env.step_tensors_orig = env.step_tensors

        def constant_reward(obs, action, member, done=None, **kwargs):
            nxt, _, term, member = env.step_tensors_orig(obs, action, member, done)
            return nxt, torch.ones(obs.shape[0]), term, member  # ignores done on purpose

        env.step_tensors = constant_reward
        planner = small_planner(env, planning_horizon=6, num_particles=2)
        returns, _ = planner.particle_returns(torch.zeros(1, 1), torch.zeros(1, 3, 6, 1))
        # steps 1, 2, 3 count (the terminating step's reward is kept), 4..6 do not
        torch.testing.assert_close(returns, torch.full((1, 3, 2), 3.0))

    def test_first_action_close_to_lqr(self):
        env = double_integrator()
        x0 = np.array([1.0, 0.0])
        horizon = 10
        lqr = float(finite_horizon_lqr_action(env, x0, horizon)[0])
        planner = PETSPlanner(env, planning_horizon=horizon, optim_steps=8, num_candidates=400,
                              top_k=40, num_particles=1, min_std=0.005, seed=0)
        action = planner(TensorDict({"observation": torch.tensor(x0)}, []))["action"]
        assert abs(lqr) > 3.0  # the test is not trivially satisfied by the centre action
        assert abs(float(action) - lqr) < 0.4, (float(action), lqr)  # 2% of the range

    def test_warm_start_shifts_and_resets(self):
        env = double_integrator()
        planner = small_planner(env)
        seen = []
        orig = planner.optimizer.optimize

        def recording(score_fn, init_mean, **kw):
            seen.append(init_mean.clone())
            return orig(score_fn, init_mean, **kw)

        planner.optimizer.optimize = recording
        td = TensorDict({"observation": torch.tensor([1.0, 0.0])}, [])
        planner(td)
        plan = planner._plan.clone()
        planner(td)
        torch.testing.assert_close(seen[1][:, :-1], plan[:, 1:])
        assert (seen[1][:, -1] == 0).all() and (plan[:, 1:] != 0).any()
        planner.reset()
        planner(td)
        assert (seen[2] == 0).all()
        # torchrl's InitTracker flag resets the row it marks
        batch = TensorDict({"observation": torch.ones(2, 2),
                            "is_init": torch.tensor([[True], [False]])}, [2])
        planner(TensorDict({"observation": torch.ones(2, 2)}, [2]))
        plan = planner._plan.clone()
        planner(batch)
        assert (seen[-1][0] == 0).all()
        torch.testing.assert_close(seen[-1][1, :-1], plan[1, 1:])

    def test_member_bookkeeping_tsinf_vs_ts1(self):
        for propagation in ("tsinf", "ts1"):
            env = small_model_env(members=4, propagation="tsinf")
            env.dynamics_model.ensemble.set_elites([0, 2, 3])
            calls = []
            orig = env.step_tensors

            def recording(obs, action, member, done=None, *, propagation=None, dtype=None,
                          _orig=orig, _calls=calls):
                out = _orig(obs, action, member, done, propagation=propagation, dtype=dtype)
                _calls.append((member.clone(), out[3].clone()))
                return out

            env.step_tensors = recording
            planner = small_planner(env, num_particles=6, propagation=propagation)
            planner(TensorDict({"observation": torch.zeros(4, dtype=torch.float64)}, []))
            assert env.propagation == "tsinf"  # the env's own setting is restored
            h = planner.planning_horizon
            assert len(calls) == h * planner.optim_steps
            for start in range(0, len(calls), h):
                rollout = calls[start:start + h]
                first_in = rollout[0][0].view(-1, 6)  # [candidates, particles]
                # each candidate's 6 particles are spread evenly over the 3 elites
                for row in first_in:
                    assert sorted(row.tolist()) == sorted([0, 2, 3] * 2)
                outs = torch.stack([out for _, out in rollout])  # [H, rows]
                assert set(outs.unique().tolist()) <= {0, 2, 3}  # only elites are used
                if propagation == "tsinf":
                    assert (outs == rollout[0][0]).all()  # member fixed over the horizon
                else:
                    assert (outs != rollout[0][0]).any()  # redrawn every step
                    assert (outs[1:] != outs[:-1]).any()

    def test_bf16_autocast_goes_through_the_model(self):
        env = small_model_env()
        planner = small_planner(env, autocast_dtype=torch.bfloat16)
        seen = []
        orig = env.dynamics_model.sample

        def spy(*args, **kwargs):
            seen.append((kwargs.get("dtype"), env.dynamics_model.sample_dtype))
            return orig(*args, **kwargs)

        env.dynamics_model.sample = spy
        action = planner(TensorDict({"observation": torch.zeros(4)}, []))["action"]
        assert torch.isfinite(action).all() and action.dtype == torch.float32
        # the compute dtype is an argument of the step, the model's attribute is never patched
        assert seen and all(d == (torch.bfloat16, None) for d in seen)

    def test_disagreement_penalty_steers_back_to_the_data(self):
        # Zero reward everywhere: only the penalty can tell candidates apart. The nominal
        # step's "disagreement" is the distance of the position from 0 (where the data would
        # be), so from x = 1 the plan must push the cart back, hard.
        class PenalisedEnv(LinearModelEnv):
            def nominal_step(self, obs, action, done=None, *, dtype=None):
                nxt = obs @ self.A.T + action @ self.B.T
                zero = torch.zeros(obs.shape[:-1], device=obs.device)
                return nxt, zero, zero.bool(), nxt[..., 0].abs()

        def make():
            A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
            return PenalisedEnv(A, B, np.zeros((2, 2)), np.zeros((1, 1)), -10.0, 10.0)

        obs = TensorDict({"observation": torch.tensor([1.0, 0.0])}, [])
        kw = dict(planning_horizon=15, optim_steps=4, num_candidates=64, top_k=8)
        actions = [float(small_planner(make(), seed=s, disagreement_coef=1.0, **kw)(
            obs.clone())["action"]) for s in range(3)]
        assert all(a < -5.0 for a in actions), actions
        planner = small_planner(make(), disagreement_coef=1.0, **kw)
        planner(obs.clone())
        # particle rows (64 x 4 per step) plus one nominal row per candidate (1 "elite")
        assert planner.last_info["model_rows"] == (64 * 4 + 64) * 15 * 4
        # without the penalty the zero reward leaves the first action undecided
        free = [float(small_planner(make(), seed=s, **kw)(obs.clone())["action"])
                for s in range(3)]
        assert not all(a < -5.0 for a in free), free
        with pytest.raises(ValueError, match="nominal_step"):
            small_planner(double_integrator(), disagreement_coef=1.0)
        with pytest.raises(ValueError, match="disagreement_coef"):
            small_planner(make(), disagreement_coef=-1.0)

    def test_disagreement_penalty_with_model_env(self):
        env = small_model_env(propagation="ts1")
        obs = TensorDict({"observation": torch.tensor([0.0, 0.05, 0.0, 0.0])}, [])
        planner = small_planner(env, propagation="ts1", disagreement_coef=2.0)
        action = planner(obs)["action"]
        assert torch.isfinite(action).all() and action.abs().max() <= 3.0
        assert planner.settings()["disagreement_coef"] == 2.0
        # 16 x 4 particles plus 16 nominal rows on each of the 4 elites, 5 steps, 2 iterations
        assert planner.last_info["model_rows"] == (16 * 4 + 16 * 4) * 5 * 2

    def test_epistemic_needs_tsinf(self):
        with pytest.raises(ValueError, match="tsinf"):
            small_planner(double_integrator(), propagation="ts1", epistemic_coef=-1.0)

    def test_bad_arguments(self):
        env = double_integrator()
        with pytest.raises(ValueError, match="propagation"):
            small_planner(env, propagation="ts2")
        with pytest.raises(ValueError, match="optimizer"):
            small_planner(env, optimizer="adam")
        with pytest.raises(ValueError, match="non-finite"):
            small_planner(env)(TensorDict({"observation": torch.tensor([math.nan, 0.0])}, []))

    def test_seeded_planner_is_deterministic(self):
        env = small_model_env()
        obs = TensorDict({"observation": torch.tensor([0.0, 0.1, 0.0, 0.0])}, [])
        p1 = small_planner(env, seed=3)
        a1 = p1(obs.clone())["action"]
        env2 = small_model_env()
        p2 = small_planner(env2, seed=3)
        a2 = p2(obs.clone())["action"]
        torch.testing.assert_close(a1, a2, rtol=0, atol=0)
        assert torch.equal(p1.last_plan, p2.last_plan)
        # another seed (same model, same model env seed) plans something else
        p3 = small_planner(small_model_env(), seed=4)
        a3 = p3(obs.clone())["action"]
        assert not torch.equal(p3.last_plan, p1.last_plan)
        assert not torch.equal(a3, a1)


class TestTopCandidatesRename:
    """CEM's "elites" are "top candidates" now; the old names still work, with a warning."""

    def test_deprecated_aliases(self):
        with pytest.warns(DeprecationWarning, match="keep_top_fraction"):
            opt = ICEMOptimizer(1, 4, num_candidates=16, top_k=4, optim_steps=2,
                                keep_elites_fraction=0.5,
                                generator=torch.Generator().manual_seed(0))
        assert opt.keep_top_fraction == 0.5 and opt.num_kept == 2
        res = opt.optimize(lambda u: -u.pow(2).sum((-1, -2)), torch.zeros(1, 4, 1))
        with pytest.warns(DeprecationWarning, match="top_candidates"):
            assert res.elites is res.top_candidates
        with pytest.warns(DeprecationWarning, match="top_score_mean"):
            assert torch.equal(res.elite_score_mean, res.top_score_mean)
        with pytest.warns(DeprecationWarning, match="prev_top"):
            opt.optimize(lambda u: -u.pow(2).sum((-1, -2)), torch.zeros(1, 4, 1),
                         prev_elites=opt.shift_top_candidates(res.top_candidates))
        with pytest.raises(TypeError, match="unexpected keyword"):
            opt.optimize(lambda u: -u.pow(2).sum((-1, -2)), torch.zeros(1, 4, 1), prev=None)
        with pytest.warns(DeprecationWarning, match="keep_top_fraction"):
            planner = small_planner(double_integrator(), optimizer="icem",
                                    keep_elites_fraction=0.25)
        assert planner.settings()["keep_top_fraction"] == 0.25

    def test_cli_flag(self):
        import argparse

        from torchrl_mbrl.pets import PETSConfig

        parser = argparse.ArgumentParser()
        PETSConfig.add_arguments(parser)
        args = parser.parse_args(["--top-candidates", "7", "--elites", "3"])
        # CEM's top-k and the ensemble's elite members are two options with two flags
        assert PETSConfig.overrides_from_args(args) == {"top_k": 7, "num_elites": 3}

    def test_optimizer_sampling_is_public(self):
        opt = CEMOptimizer(2, 3, num_candidates=8, top_k=2,
                           generator=torch.Generator().manual_seed(0))
        draws = opt.sample(torch.zeros(4, 3, 2), torch.full((4, 3, 2), 0.5), 6)
        assert draws.shape == (4, 6, 3, 2) and draws.abs().max() <= 1.0


# --------------------------------------------------------------------------------------------
class TestPlannerObjects:
    """PETSPlanner(model_env, optimizer, objective): objects in, as mbrl-lib's agents take them."""

    OBS = TensorDict({"observation": torch.tensor([0.0, 0.1, 0.0, 0.0])}, [])

    @pytest.mark.parametrize("name", ["cem", "icem"])
    def test_objects_plan_what_the_flat_keywords_plan(self, name):
        from torchrl_mbrl.planners import make_optimizer

        flat = small_planner(small_model_env(), optimizer=name, objective="cvar",
                             cvar_level=0.5)
        opt = make_optimizer(name, 1, 5, optim_steps=2, num_candidates=16, top_k=4)
        objects = PETSPlanner(small_model_env(), opt, ParticleObjective("cvar", cvar_level=0.5),
                              num_particles=4, seed=0)
        assert objects.optimizer is opt and opt.generator is objects.generator
        assert objects.settings() == flat.settings()
        for _ in range(3):  # warm-started calls (iCEM carries its top candidates over)
            a, b = flat(self.OBS.clone())["action"], objects(self.OBS.clone())["action"]
            assert torch.equal(a, b) and torch.equal(flat.last_plan, objects.last_plan)
        assert objects.planning_horizon == 5 and objects.num_candidates == 16

    def test_a_custom_optimizer_plugs_in(self):
        from torchrl_mbrl.planners import OptimResult, TrajectoryOptimizer

        class RandomShooting(TrajectoryOptimizer):
            name = "random_shooting"

            def __init__(self, action_dim, horizon, num_candidates):
                self.action_dim, self.horizon, self.init_std = action_dim, horizon, 1.0
                self.num_candidates, self.generator = num_candidates, None

            def optimize(self, score_fn, init_mean, init_std=None, prev_top=None):
                b = init_mean.shape[0]
                u = 2 * torch.rand(b, self.num_candidates, self.horizon, self.action_dim,
                                   generator=self.generator) - 1
                scores = score_fn(u)
                best = scores.argmax(1)
                top = u[torch.arange(b), best]
                return OptimResult(mean=top, std=torch.ones_like(top), best=top,
                                   best_score=scores.max(1).values, top_candidates=top[:, None],
                                   solution=top, num_evaluated=self.num_candidates,
                                   top_score_mean=scores.max(1).values)

            def settings(self):
                return dict(planning_horizon=self.horizon, optim_steps=1,
                            num_candidates=self.num_candidates, top_k=1, alpha=0.0,
                            init_std=1.0, min_std=1.0, return_mode="best")

            def evaluations_per_call(self):
                return self.num_candidates

        env = double_integrator(low=-1.0, high=1.0)
        planner = PETSPlanner(env, RandomShooting(1, 5, 64), num_particles=1, seed=0)
        action = planner(TensorDict({"observation": torch.tensor([-1.0, 0.0])}, []))["action"]
        assert float(action) > 0.0  # pushes towards the origin
        assert planner.settings()["optimizer"] == "random_shooting"
        assert planner.last_info["model_rows"] == 64 * 5

    def test_refusals(self):
        env = double_integrator()
        cem = CEMOptimizer(1, 5, num_candidates=16, top_k=4)
        with pytest.raises(TypeError, match=r"unexpected keyword.*horizon"):
            PETSPlanner(env, horizon=5)
        with pytest.raises(TypeError, match="settings of the optimizer"):
            PETSPlanner(env, cem, planning_horizon=5)
        with pytest.raises(TypeError, match="settings of the objective"):
            PETSPlanner(env, cem, ParticleObjective("cvar"), cvar_level=0.5)
        seeded = CEMOptimizer(1, 5, num_candidates=16, top_k=4,
                              generator=torch.Generator().manual_seed(0))
        with pytest.raises(ValueError, match="own generator"):
            PETSPlanner(env, seeded, seed=1)
        with pytest.raises(ValueError, match="2-dim actions"):
            PETSPlanner(env, CEMOptimizer(2, 5, num_candidates=16, top_k=4))


class TestParticleRollout:
    def test_fast_and_tensordict_paths_agree(self):
        from torchrl.envs import StepCounter, TransformedEnv

        from torchrl_mbrl.planners import ParticleRollout

        base = small_model_env(propagation="expectation")  # deterministic: both paths agree
        fast = ParticleRollout(base, num_particles=3)
        via_td = ParticleRollout(TransformedEnv(base, StepCounter()), num_particles=3)
        assert (fast.path, via_td.path) == ("step_tensors", "rollout")
        obs = torch.randn(2, 4, generator=torch.Generator().manual_seed(0)) * 0.1
        actions = 6 * torch.rand(2, 5, 4, 1, generator=torch.Generator().manual_seed(1)) - 3
        outs = [r(obs, actions, propagation="expectation", discount=0.9,
                  generator=torch.Generator().manual_seed(2),
                  terminal_value=lambda s: s[:, 0]) for r in (fast, via_td)]
        for key in ("returns", "final_state", "done", "terminal", "members"):
            torch.testing.assert_close(getattr(outs[0], key), getattr(outs[1], key))
        assert outs[0].returns.shape == (2, 5, 3) and outs[0].model_rows == 2 * 5 * 3 * 4
        with pytest.raises(ValueError, match="step_tensors"):
            via_td(obs, actions, propagation="expectation", generator=None, record=True)

    def test_record_keeps_every_step(self):
        from torchrl_mbrl.planners import ParticleRollout

        env = double_integrator()
        rollout = ParticleRollout(env, num_particles=2)
        obs = torch.tensor([[1.0, 0.0]])
        actions = torch.full((1, 1, 3, 1), 0.5)
        out = rollout(obs, actions, propagation="tsinf", generator=None, record=True,
                      discount=0.5)
        assert out.states.shape == (1, 1, 2, 4, 2) and out.rewards.shape == (1, 1, 2, 3)
        torch.testing.assert_close(out.states[..., 0, :], obs.expand(1, 1, 2, 2))
        torch.testing.assert_close(out.states[..., -1, :], out.final_state)
        # the recorded rewards are undiscounted; the return is their discounted sum
        weights = torch.tensor([1.0, 0.5, 0.25])
        torch.testing.assert_close(out.returns, (out.rewards * weights).sum(-1))
