"""PILCO's analytic moments (trig augmentation, squashing, controllers, saturating cost,
one propagation step) against Monte Carlo, and autograd gradients against finite differences."""

from __future__ import annotations

import math

import pytest
import torch

from torchrl_mbrl.pilco.controllers import LinearController, RBFController, Squash
from torchrl_mbrl.pilco.cost import SaturatingCost, cartpole_tip_cost
from torchrl_mbrl.pilco.moments import se_moment_match
from torchrl_mbrl.pilco.propagation import (
    augment_angles,
    augmented_input_indices,
    propagate,
    trig_moments,
)

NUM_SAMPLES = 200_000
F64 = torch.float64


def _random_gaussian(dim: int, seed: int, scale: float = 0.5) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    mean = torch.randn(dim, generator=gen, dtype=F64)
    a = scale * torch.randn(dim, dim, generator=gen, dtype=F64)
    return mean, a @ a.T + 0.05 * torch.eye(dim, dtype=F64)


def _samples(mean: torch.Tensor, cov: torch.Tensor, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    eps = torch.randn(NUM_SAMPLES, mean.shape[0], generator=gen, dtype=F64)
    return mean + eps @ torch.linalg.cholesky(cov).T


def _mc_moments(
    x: torch.Tensor, y: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    my = y.mean(0)
    yc, xc = y - my, x - x.mean(0)
    n = x.shape[0] - 1
    return my, yc.T @ yc / n, xc.T @ yc / n


def _assert_moments(
    analytic: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    mc: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> None:
    """Mean within 1 % (of max(|mean|, std) per dim), cov and cross-cov within 3 % (Frobenius)."""
    (m, s, c), (m_mc, s_mc, c_mc) = analytic, mc
    scale = torch.maximum(m_mc.abs(), torch.diagonal(s_mc).sqrt())
    assert ((m - m_mc).abs() <= 0.01 * scale).all(), (m, m_mc)
    assert torch.linalg.norm(s - s_mc) <= 0.03 * torch.linalg.norm(s_mc), (s, s_mc)
    assert torch.linalg.norm(c - c_mc) <= 0.03 * torch.linalg.norm(c_mc), (c, c_mc)


class TestTrigMoments:
    def test_augment_angles_matches_monte_carlo(self) -> None:
        mean, cov = _random_gaussian(4, seed=0)
        angle_dims = [1, 3]
        x = _samples(mean, cov, seed=1)
        z = torch.cat([x, torch.sin(x[:, angle_dims]), torch.cos(x[:, angle_dims])], 1)
        mz, sz, cxz = augment_angles(mean, cov, angle_dims)
        _assert_moments((mz, sz, cxz), _mc_moments(x, z))

    def test_layout_is_the_task_preprocessing_layout(self) -> None:
        from torchrl_mbrl.envs import Task

        task = Task("x", 4, 1, lambda o, a, n: o[..., 0], angle_dims=(2,))
        x = torch.randn(3, 4, dtype=F64)
        z = torch.cat([x, torch.sin(x[:, [2]]), torch.cos(x[:, [2]])], 1)
        assert torch.equal(z[:, augmented_input_indices(4, [2])], task.obs_preprocess(x))

    def test_general_features_with_phase(self) -> None:
        mean, cov = _random_gaussian(2, seed=2)
        freqs = torch.tensor([[1.0, 0.0], [2.0, -1.0], [0.0, 3.0]], dtype=F64)
        phases = torch.tensor([0.3, 0.0, math.pi / 2], dtype=F64)
        x = _samples(mean, cov, seed=3)
        mf, sf, grad = trig_moments(mean, cov, freqs, phases)
        _assert_moments((mf, sf, cov @ grad), _mc_moments(x, torch.sin(x @ freqs.T + phases)))


class TestSquash:
    @pytest.mark.parametrize("kind", ["sin", "sin3"])
    def test_matches_monte_carlo(self, kind: str) -> None:
        mean, cov = _random_gaussian(2, seed=4, scale=0.8)
        low = torch.tensor([-2.0, 0.0], dtype=F64)
        high = torch.tensor([2.0, 5.0], dtype=F64)
        squash = Squash(low, high, kind)
        x = _samples(mean, cov, seed=5)
        u = squash(x)
        assert (u >= low - 1e-12).all() and (u <= high + 1e-12).all()
        mu, su, jac = squash.moment_match(mean, cov)
        _assert_moments((mu, su, cov @ jac), _mc_moments(x, u))

    def test_sin3_is_flat_at_the_bound(self) -> None:
        squash = Squash(-torch.ones(1, dtype=F64), torch.ones(1, dtype=F64), "sin3")
        x = torch.tensor([[math.pi / 2]], dtype=F64, requires_grad=True)
        (g,) = torch.autograd.grad(squash(x).sum(), x, create_graph=True)
        assert squash(x).item() == pytest.approx(1.0)
        assert g.abs().item() < 1e-12  # first derivative zero at the bound ...
        (g2,) = torch.autograd.grad(g.sum(), x)
        assert g2.abs().item() < 1e-12  # ... and second, unlike plain sin


class TestControllers:
    @pytest.mark.parametrize("squash", ["sin", "sin3", "none"])
    def test_linear_controller_matches_monte_carlo(self, squash: str) -> None:
        mean, cov = _random_gaussian(5, seed=6, scale=0.3)
        ctrl = LinearController(5, 2, max_action=3.0, squash=squash, init_std=0.5, seed=0)
        with torch.no_grad():
            ctrl.bias.copy_(torch.tensor([0.2, -0.4]))
            x = _samples(mean, cov, seed=7)
            _assert_moments(ctrl.moment_match(mean, cov), _mc_moments(x, ctrl(x)))

    def test_rbf_pre_action_matches_monte_carlo(self) -> None:
        mean, cov = _random_gaussian(3, seed=8, scale=0.4)
        ctrl = RBFController(3, 2, num_basis=20, max_action=1.0, squash="none", seed=1,
                             target_std=1.0, spread=1.0)
        with torch.no_grad():
            x = _samples(mean, cov, seed=9)
            _assert_moments(ctrl.moment_match(mean, cov), _mc_moments(x, ctrl(x)))

    def test_rbf_controller_is_the_gp_mean_of_its_pseudo_data(self) -> None:
        # With tiny noise the network interpolates its pseudo-targets.
        ctrl = RBFController(2, 1, num_basis=5, max_action=1.0, squash="none", noise_var=1e-8,
                             spread=2.0, seed=3)
        with torch.no_grad():
            out = ctrl(ctrl.pseudo_inputs)
        torch.testing.assert_close(out, ctrl.pseudo_targets, atol=1e-5, rtol=0)

    def test_rbf_with_squash_uses_the_squash_moments(self) -> None:
        # PILCO's RBF controller squashes the Gaussian projection of its pre-action: it
        # treats (x, u~) as jointly Gaussian, N([mean, m_pre], [[cov, c_pre], [c_pre^T, s_pre]])
        # (m_pre, s_pre, c_pre: checked against Monte Carlo in
        # test_rbf_pre_action_matches_monte_carlo), and returns the moments of
        # u = squash(u~) and Cov[x, u]. Independent computation: sample that joint Gaussian
        # (NUM_SAMPLES = 200k), squash the samples, take the sample moments; the tolerances
        # of _assert_moments (mean 1 % of max(|mean|, std), i.e. ~4.5 standard errors;
        # cov and cross-cov 3 % in Frobenius norm). The pre-action's std (~0.4) puts sin3
        # in its nonlinear range: its linearisation (3 u~) misses the cov by ~50 %.
        mean, cov = _random_gaussian(3, seed=10, scale=0.4)
        ctrl = RBFController(3, 1, num_basis=10, max_action=2.0, squash="sin3", seed=2,
                             target_std=1.0, spread=1.0)
        with torch.no_grad():
            m_pre, s_pre, c_pre = ctrl.pre_moment_match(mean, cov)
            joint_mean = torch.cat([mean, m_pre])
            joint_cov = torch.cat([torch.cat([cov, c_pre], 1), torch.cat([c_pre.T, s_pre], 1)])
            z = _samples(joint_mean, joint_cov, seed=13)
            x, pre_action = z[:, :3], z[:, 3:]
            assert float(pre_action.std()) > 0.3  # the squash is not near-linear here
            _assert_moments(ctrl.moment_match(mean, cov), _mc_moments(x, ctrl.squash(pre_action)))

    def test_bad_bounds_fail_early(self) -> None:
        with pytest.raises(ValueError, match="action bounds"):
            LinearController(3, 1)
        with pytest.raises(ValueError, match=r"inputs \[\.\.\., 3\]"):
            LinearController(3, 1, max_action=1.0)(torch.zeros(2, dtype=F64))


class TestSaturatingCost:
    def test_expected_cost_and_variance_match_monte_carlo(self) -> None:
        mean, cov = _random_gaussian(6, seed=11, scale=0.3)
        mean[5] = -0.8  # near the cart-pole target (cos = -1) so the cost is not saturated
        cost = cartpole_tip_cost()
        x = _samples(mean, cov, seed=12)
        c = cost(x)
        mean_c, var_c = cost.expected(mean, cov)
        assert abs(mean_c - c.mean()) <= 0.01 * c.mean()
        assert abs(var_c - c.var()) <= 0.03 * c.var()

    def test_isotropic_known_value(self) -> None:
        cost = SaturatingCost(torch.zeros(2), torch.eye(2) / 0.25**2)
        mean_c, _ = cost.expected(torch.zeros(2, dtype=F64), torch.zeros(2, 2, dtype=F64))
        assert mean_c.item() == pytest.approx(0.0, abs=1e-12)
        far, var = cost.expected(torch.full((2,), 10.0, dtype=F64), torch.eye(2, dtype=F64))
        assert far.item() == pytest.approx(1.0, abs=1e-6) and var.item() < 1e-6

    def test_cartpole_cost_is_the_env_reward(self) -> None:
        from torchrl_mbrl.envs.cartpole_swingup import CartPoleSwingUpEnv

        env = CartPoleSwingUpEnv()
        states = torch.randn(50, 4, dtype=F64) * 2.0
        z = torch.cat([states, torch.sin(states[:, [2]]), torch.cos(states[:, [2]])], 1)
        reward = torch.as_tensor(env.reward_of(states.numpy()))
        torch.testing.assert_close(1.0 - cartpole_tip_cost()(z), reward)

    def test_rejects_bad_weights(self) -> None:
        with pytest.raises(ValueError, match="symmetric"):
            SaturatingCost(torch.zeros(2), torch.tensor([[1.0, 1.0], [0.0, 1.0]]))


class _ToyDynamics:
    """A deterministic SE 'GP mean' increment model (the GP helper's moment function)."""

    def __init__(self, in_dim: int, out_dim: int, seed: int) -> None:
        gen = torch.Generator().manual_seed(seed)
        self.inputs = torch.randn(15, in_dim, generator=gen, dtype=F64)
        self.beta = 0.3 * torch.randn(out_dim, 15, generator=gen, dtype=F64)
        self.ell = 1.0 + torch.rand(out_dim, in_dim, generator=gen, dtype=F64)
        self.sf2 = torch.ones(out_dim, dtype=F64)

    def __call__(self, q: torch.Tensor) -> torch.Tensor:
        from torchrl_mbrl.pilco.moments import se_kernel

        k = se_kernel(q, self.inputs, self.ell, self.sf2)  # [E, B, n]
        return torch.einsum("ebn,en->be", k, self.beta)

    def moment_match(self, m: torch.Tensor, s: torch.Tensor):
        return se_moment_match(self.inputs, self.beta, self.ell, self.sf2, m, s)


class _MomentMatchCall(torch.nn.Module):
    """``forward = controller.moment_match``, so torch.func.functional_call can swap parameters."""

    def __init__(self, controller: torch.nn.Module) -> None:
        super().__init__()
        self.controller = controller

    def forward(self, m: torch.Tensor, s: torch.Tensor):
        return self.controller.moment_match(m, s)


class TestPropagate:
    def test_one_step_matches_monte_carlo_for_small_noise(self) -> None:
        # With a small input spread the Gaussian projections inside the step are accurate,
        # so the next-state moments agree with sampling the true composite map.
        d, angle_dims = 3, [1]
        p = d + len(angle_dims)
        mean = torch.tensor([0.2, 2.5, -0.3], dtype=F64)
        cov = torch.diag(torch.tensor([0.05, 0.08, 0.04], dtype=F64)) ** 2
        ctrl = LinearController(p, 1, max_action=2.0, squash="sin", init_std=0.5, seed=0)
        dyn = _ToyDynamics(p + 1, d, seed=1)
        with torch.no_grad():
            m1, s1, info = propagate(mean, cov, ctrl, dyn, angle_dims)
            x = _samples(mean, cov, seed=2)
            z = torch.cat([x, torch.sin(x[:, angle_dims]), torch.cos(x[:, angle_dims])], 1)
            zp = z[:, augmented_input_indices(d, angle_dims)]
            u = ctrl(zp)
            x1 = x + dyn(torch.cat([zp, u], 1))
        m_mc, s_mc, _ = _mc_moments(x, x1)
        scale = torch.diagonal(s_mc).sqrt()
        assert ((m1 - m_mc).abs() <= 0.05 * scale).all()
        assert torch.linalg.norm(s1 - s_mc) <= 0.05 * torch.linalg.norm(s_mc)
        _, _, c_xu = _mc_moments(x, u)
        assert torch.linalg.norm(info["state_action_cov"] - c_xu) <= 0.03 * torch.linalg.norm(c_xu)

    @pytest.mark.parametrize("kind", ["rbf", "linear"])
    def test_gradcheck_through_one_step_and_the_cost(self, kind: str) -> None:
        d, angle_dims = 2, [0]
        if kind == "rbf":
            ctrl = RBFController(3, 1, num_basis=4, max_action=2.0, squash="sin3", seed=0)
        else:
            ctrl = LinearController(3, 1, max_action=2.0, squash="sin", init_std=0.5, seed=0)
        adapter = _MomentMatchCall(ctrl)
        dyn = _ToyDynamics(4, d, seed=3)
        cost = SaturatingCost(torch.tensor([0.0, 1.0]), torch.eye(2) * 4.0, indices=[2, 3])
        names = [n for n, _ in adapter.named_parameters()]

        class Bound:
            def __init__(self, params: dict[str, torch.Tensor]) -> None:
                self.params = params

            def moment_match(self, m: torch.Tensor, s: torch.Tensor):
                return torch.func.functional_call(adapter, self.params, (m, s))

        def objective(mean: torch.Tensor, chol: torch.Tensor, *params: torch.Tensor):
            ctrl_fn = Bound(dict(zip(names, params, strict=True)))
            m1, s1, _ = propagate(mean, chol @ chol.T, ctrl_fn, dyn, angle_dims)
            mz, sz, _ = augment_angles(m1, s1, angle_dims)
            mean_c, var_c = cost.expected(mz, sz)
            return mean_c + 0.1 * var_c

        args = (
            torch.tensor([2.8, 0.1], dtype=F64, requires_grad=True),
            torch.tensor([[0.2, 0.0], [0.05, 0.15]], dtype=F64, requires_grad=True),
            *(p.detach().clone().requires_grad_() for p in adapter.parameters()),
        )
        assert torch.autograd.gradcheck(objective, args, eps=1e-6, atol=1e-6, rtol=1e-4)

    def test_rejects_batched_input(self) -> None:
        ctrl = LinearController(3, 1, max_action=1.0)
        with pytest.raises(ValueError, match="one Gaussian"):
            propagate(torch.zeros(2, 2), torch.zeros(2, 2, 2), ctrl, _ToyDynamics(4, 2, 0), [0])
