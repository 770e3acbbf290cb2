"""The learned terminal value (torchrl_mbrl.value) and PETS(terminal_value=...): an extension."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from torchrl_mbrl.envs import Task
from torchrl_mbrl.pets import PETS, PETSConfig
from torchrl_mbrl.value import SACValueLearner, TDValueLearner, ValueConfig, make_value_learner

TINY = dict(
    num_members=3, num_elites=3, hidden_sizes=(32,), planning_horizon=5, optim_steps=2,
    num_candidates=16, top_k=4, num_particles=2, progress=False,
    max_epochs=5, trainer_kwargs={"min_steps": 0}, lenses=False,
    value_hidden_sizes=(32, 32), value_batch_size=16, value_utd=2,
)
ONE = torch.ones(1)


def chain_task(length: int = 5) -> Task:
    """x' = x + 1 with reward 1; terminated on reaching ``length``: V(x) is known exactly."""
    return Task(
        env_id="chain", obs_dim=1, action_dim=1,
        reward_fn=lambda o, a, n: torch.ones(o.shape[:-1]),
        termination_fn=lambda o, a, n: n[..., 0] >= length,
    )


def chain_data(length: int = 5, copies: int = 20) -> tuple[torch.Tensor, ...]:
    x = torch.arange(length, dtype=torch.float32).repeat(copies)[:, None]
    return x, torch.zeros_like(x), x + 1.0


class TestTD:
    def test_learns_the_discounted_steps_to_termination_by_default(self):
        gamma, length = 0.9, 5
        cfg = ValueConfig(terminal_value="td", value_discount=gamma, value_hidden_sizes=(32, 32),
                          value_lr=1e-2, value_batch_size=64, value_tau=0.2, value_utd=0)
        v = TDValueLearner(chain_task(length), -ONE, ONE, cfg, seed=0)
        v.add(*chain_data(length))
        assert len(v) == 100 and v.owed_updates == 0  # utd 0 owes nothing
        v.update(600)
        x = torch.arange(length, dtype=torch.float32)[:, None]
        exact = (1 - gamma ** (length - x[:, 0])) / (1 - gamma)  # 4.10, 3.44, 2.71, 1.9, 1
        torch.testing.assert_close(v(x), exact, rtol=0.05, atol=0.05)
        stats = v.pop_stats()
        assert stats["value/updates"] == 600 and stats["value/critic_loss"] >= 0
        assert v.pop_stats() == {}  # nothing since

    @pytest.mark.parametrize("lam", [0.0, 1.0])
    def test_learns_it_with_td0_and_monte_carlo(self, lam):
        gamma, length = 0.9, 5
        cfg = ValueConfig(terminal_value="td", value_discount=gamma, value_hidden_sizes=(32, 32),
                          value_lr=1e-2, value_batch_size=64, value_tau=0.2, value_lambda=lam)
        v = TDValueLearner(chain_task(length), -ONE, ONE, cfg, seed=0)
        v.add(*chain_data(length))
        v.update(600)
        x = torch.arange(length, dtype=torch.float32)[:, None]
        exact = (1 - gamma ** (length - x[:, 0])) / (1 - gamma)
        torch.testing.assert_close(v(x), exact, rtol=0.05, atol=0.05)

    @pytest.mark.parametrize("lam", [1.0, 0.5, 0.0])
    def test_lambda_returns_follow_the_recursion(self, lam):
        # a terminated episode 0..4, then a piece 0..2 cut before its end (it bootstraps)
        gamma = 0.9
        cfg = ValueConfig(terminal_value="td", value_discount=gamma, value_lambda=lam,
                          value_clip=False)  # the recursion itself (clipping: below)
        v = TDValueLearner(chain_task(5), -ONE, ONE, cfg, seed=0)
        x = torch.tensor([0.0, 1, 2, 3, 4, 0, 1, 2])[:, None]
        v.add(x, torch.zeros_like(x), x + 1)
        v._prepare_update()
        boot = v.target_net(x + 1).squeeze(-1).detach().double()  # V'(s_{t+1})
        # the forward view (Sutton & Barto, eq. 12.3), not the code's backward recursion: the
        # lambda-weighted mix of the n-step returns G_t^(n) = sum_{k<n} gamma^k r_{t+k} +
        # gamma^n V'(s_{t+n}), up to the end of the piece (no V' after the termination at 4)
        pieces, terminated = [(0, 4), (5, 7)], {4}
        expected = []
        for first, end in pieces:
            for t in range(first, end + 1):
                steps = end - t + 1
                n_step = []
                for n in range(1, steps + 1):
                    g = sum(gamma**k * 1.0 for k in range(n))  # every reward is 1
                    if t + n - 1 not in terminated:
                        g += gamma**n * float(boot[t + n - 1])
                    n_step.append(g)
                mixed = sum((1 - lam) * lam ** (n - 1) * n_step[n - 1] for n in range(1, steps))
                expected.append(mixed + lam ** (steps - 1) * n_step[-1])
        if lam == 0.0:
            assert "target" not in v._data  # TD(0) bootstraps inside each gradient step
            targets = v._critic_target({k: t[:8] for k, t in v._data.items()})
        else:
            targets = v._data["target"][:8]
        torch.testing.assert_close(targets, torch.tensor(expected, dtype=torch.float32))
        if lam == 1.0:  # the discounted return to termination, whatever the network says
            torch.testing.assert_close(v._data["target"][:5],
                                       torch.tensor([4.0951, 3.439, 2.71, 1.9, 1.0]))

    def test_truncation_bootstraps(self):
        # the same chain without termination: every value tends to 1 / (1 - gamma) = 10
        task = Task(env_id="loop", obs_dim=1, action_dim=1,
                    reward_fn=lambda o, a, n: torch.ones(o.shape[:-1]))
        cfg = ValueConfig(terminal_value="td", value_discount=0.9, value_hidden_sizes=(32, 32),
                          value_lr=1e-2, value_batch_size=64, value_tau=0.2, value_lambda=0.0)
        v = TDValueLearner(task, -ONE, ONE, cfg, seed=0)
        v.add(*chain_data())
        v.update(600)
        assert v(torch.tensor([[0.0], [4.0]])).min() > 8.0


class TestSAC:
    def test_critic_learns_the_reward_and_actor_its_maximum(self):
        # one-step episodes (always terminated) with reward -(a - 0.5)^2: Q(s, a) is the
        # reward itself, and V(s) = Q(s, mu(s)) is ~0 once the actor has found a = 0.5
        task = Task(env_id="bandit", obs_dim=1, action_dim=1,
                    reward_fn=lambda o, a, n: -(a[..., 0] - 0.5) ** 2,
                    termination_fn=lambda o, a, n: torch.ones(o.shape[:-1], dtype=torch.bool))
        cfg = ValueConfig(terminal_value="sac", value_hidden_sizes=(32, 32), value_lr=1e-2,
                          value_batch_size=64, value_utd=1)
        v = SACValueLearner(task, -ONE, ONE, cfg, seed=0)
        gen = torch.Generator().manual_seed(0)
        a = torch.rand(400, 1, generator=gen) * 2 - 1
        v.add(torch.zeros(400, 1), a, torch.zeros(400, 1))
        assert v.owed_updates == 400 * cfg.value_utd
        assert v.update() == 400
        obs = torch.zeros(3, 1)
        q = v._q(v.critics, obs, torch.tensor([[-0.5], [0.5], [1.0]])).min(-1).values
        torch.testing.assert_close(q, torch.tensor([-1.0, 0.0, -0.25]), atol=0.08, rtol=0.0)
        with torch.no_grad():
            mean, _ = v._dist(obs)
        assert abs(float(torch.tanh(mean[0, 0])) - 0.5) < 0.15
        assert float(v(obs).min()) > -0.08
        assert v.owed_updates == 0 and v.num_updates == 400

    def test_actions_are_scaled_to_unit_range(self):
        v = make_value_learner(ValueConfig(terminal_value="sac"), chain_task(),
                               -2 * ONE, 4 * ONE)
        torch.testing.assert_close(v.scale_action(torch.tensor([[-2.0], [1.0], [4.0]])),
                                   torch.tensor([[-1.0], [0.0], [1.0]]))


class TestModelBranches:
    def test_branches_step_the_dynamics_and_cut_nonfinite_rows(self):
        # the chain under dynamics x' = x + 1, except that x = 2 steps to NaN
        cfg = ValueConfig(terminal_value="sac", value_branches=3, value_branch_length=3,
                          value_hidden_sizes=(8,), value_utd=0)
        v = SACValueLearner(chain_task(5), -ONE, ONE, cfg, seed=0)

        def dynamics(obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
            assert obs.shape[-1] == 1 and action.shape == obs.shape
            assert bool((action.abs() <= 1).all())  # env units, here [-1, 1]
            return torch.where(obs == 2, torch.nan, obs + 1)

        v.set_dynamics(dynamics)
        v.add(torch.tensor([[0.0], [3.0]]), torch.zeros(2, 1), torch.tensor([[1.0], [4.0]]))
        assert v.owed_branches == 6
        v.update(1)
        assert v.owed_branches == 0
        n = v.branch_pool.size()
        pool = v.checkpoint_state()["pool"]  # the filled rows, as a checkpoint keeps them
        from_zero = int((pool["obs"] == 0).sum())  # branches started at 0 (the rest at 3)
        # from 0: 0 -> 1 -> 2, then cut; from 3: 3 -> 4 -> 5, terminated
        assert n == 12 and 0 < from_zero < 6
        torch.testing.assert_close(pool["next_obs"], pool["obs"] + 1)
        assert not bool((pool["obs"] == 2).any()) and not bool((pool["obs"] == 5).any())
        torch.testing.assert_close(pool["terminated"], (pool["next_obs"][:, 0] >= 5).float())
        torch.testing.assert_close(pool["reward"], torch.ones(n))
        stats = v.pop_stats()
        assert stats["value/branch_nonfinite_cut"] == from_zero
        assert stats["value/branch_rows"] == 12 and stats["value/model_pool"] == 12

    def test_pool_keeps_the_newest_rows_and_batches_mix(self):
        cfg = ValueConfig(terminal_value="sac", value_branches=4, value_branch_capacity=6,
                          value_real_ratio=0.25, value_batch_size=16, value_hidden_sizes=(8,),
                          value_utd=0)
        v = SACValueLearner(chain_task(100), -ONE, ONE, cfg, seed=0)
        v.set_dynamics(lambda obs, action: obs + 100.0)  # model rows have next_obs >= 100
        v.add(torch.zeros(2, 1), torch.zeros(2, 1), torch.ones(2, 1))
        v.update(1)  # 8 branches owed, only the 6 the pool can hold are rolled out
        assert v.branch_pool.size() == 6 and v.branch_pool.pos == 0 and v.owed_branches == 0
        v.add(torch.zeros(1, 1), torch.zeros(1, 1), torch.ones(1, 1))
        v.update(1)  # 4 more overwrite the oldest 4
        assert v.branch_pool.size() == 6 and v.branch_pool.pos == 4
        batch = v._batch()
        assert batch["obs"].shape == (16, 1)
        assert bool((batch["next_obs"][:4] == 1).all())  # 25 % real rows first
        assert bool((batch["next_obs"][4:] == 100).all())

    def test_a_batch_keeps_one_real_row_and_draws_real_rows_first(self):
        # value_real_ratio * batch_size rounds to 0: one real row still leads the batch; the
        # draws are one randint over the real rows, then the pool's one randint
        cfg = ValueConfig(terminal_value="sac", value_branches=2, value_real_ratio=0.01,
                          value_batch_size=16, value_hidden_sizes=(8,), value_utd=0)
        v = SACValueLearner(chain_task(100), -ONE, ONE, cfg, seed=0)
        v.set_dynamics(lambda obs, action: obs + 100.0)
        v.add(torch.zeros(3, 1), torch.zeros(3, 1), torch.ones(3, 1))
        v.update(1)
        state = v.generator.get_state()
        batch = v._batch()
        assert bool((batch["next_obs"][:1] == 1).all())
        assert bool((batch["next_obs"][1:] >= 100).all())
        g = torch.Generator().set_state(state)
        real = torch.randint(3, (1,), generator=g)
        model = v.branch_pool.sample(15, g)
        torch.testing.assert_close(batch["obs"], torch.cat([v._data["obs"][real],
                                                            model["observations"]]))
        torch.testing.assert_close(batch["terminated"], torch.cat([
            v._data["terminated"][real], model["dones"]]))
        assert v.generator.get_state().equal(g.get_state())

    def test_branches_let_the_actor_find_what_the_real_data_never_tried(self):
        # the one-step bandit, with real actions only in [-1, -0.6]: the critic cannot see the
        # maximum at 0.5 from them; model branches (the task's reward at the actor's actions)
        # show it
        task = Task(env_id="bandit", obs_dim=1, action_dim=1,
                    reward_fn=lambda o, a, n: -(a[..., 0] - 0.5) ** 2,
                    termination_fn=lambda o, a, n: torch.ones(o.shape[:-1], dtype=torch.bool))
        gen = torch.Generator().manual_seed(0)
        a = -1 + 0.4 * torch.rand(400, 1, generator=gen)
        untried = torch.tensor([[0.0], [0.5], [1.0]])  # Q = -0.25, 0, -0.25
        error, found = {}, {}
        for branches in (0, 5):
            cfg = ValueConfig(terminal_value="sac", value_hidden_sizes=(32, 32), value_lr=1e-2,
                              value_batch_size=64, value_utd=1, value_branches=branches)
            v = SACValueLearner(task, -ONE, ONE, cfg, seed=0)
            v.set_dynamics(lambda obs, action: torch.zeros_like(obs))
            v.add(torch.zeros(400, 1), a, torch.zeros(400, 1))
            v.update()
            with torch.no_grad():
                q = v._q(v.critics, torch.zeros(3, 1), untried).min(-1).values
                found[branches] = float(torch.tanh(v._dist(torch.zeros(1, 1))[0][0, 0]))
            error[branches] = float((q - torch.tensor([-0.25, 0.0, -0.25])).abs().max())
        assert error[5] < 0.05 and abs(found[5] - 0.5) < 0.15
        assert error[0] > 0.1  # from the real actions alone the critic misses it

    def test_td_refuses_branches(self):
        with pytest.raises(ValueError, match="value_branches needs terminal_value='sac'"):
            ValueConfig(terminal_value="td", value_branches=10)

    def test_pets_branches_are_seeded_logged_and_resumed(self, tmp_path):
        cfg = dict(TINY, terminal_value="sac", max_episode_steps=8, value_branches=20,
                   value_branch_length=2)
        whole = PETS("Pendulum-v1", seed=3, **cfg).learn(3)
        again = PETS("Pendulum-v1", seed=3, **cfg).learn(3)
        planned = [r for r in whole.history if not r["random"]]
        assert all(r["value/branch_rows"] > 0 for r in planned)
        assert planned[-1]["value/model_pool"] == whole.value.branch_pool.size() > 0
        assert [r["return"] for r in again.history] == [r["return"] for r in whole.history]
        part = PETS("Pendulum-v1", seed=3, out_dir=tmp_path / "run", **cfg).learn(2)
        del part
        resumed = PETS.load(tmp_path / "run").learn(1)
        assert [r["return"] for r in resumed.history] == [r["return"] for r in whole.history]
        for k, w in _weights(whole).items():
            torch.testing.assert_close(w, _weights(resumed)[k], rtol=0, atol=0)
        assert resumed.value.branch_pool.pos == whole.value.branch_pool.pos
        for key, rows in whole.value.checkpoint_state()["pool"].items():
            torch.testing.assert_close(resumed.value.checkpoint_state()["pool"][key], rows,
                                       rtol=0, atol=0)


def test_a_diverging_value_warns():
    # rewards of the chain are 1, so at gamma 0.9 every discounted return is in [0, 10] (its
    # values are 1 to 4.1: it terminates); a mean more than 2 * 10 outside that range warns
    v = TDValueLearner(chain_task(), -ONE, ONE, ValueConfig(terminal_value="td",
                                                             value_discount=0.9))
    assert v.value_range == (0.0, 0.0)
    v.add(*chain_data())
    assert v.reward_range == (1.0, 1.0) and v.value_bound == pytest.approx(10.0)
    for mean in (-19.0, 29.0):
        v._stats, v._stat_count = {"v_mean": mean}, 1
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # inside the margin: no warning
            stats = v.pop_stats()
        assert stats["value/bound"] == pytest.approx(10.0) and stats["value/diverging"] == 0.0
    for mean in (-21.0, 31.0):
        v._stats, v._stat_count = {"v_mean": mean}, 1
        with pytest.warns(RuntimeWarning, match=f"diverging: its mean on the last batches is "
                                                f"{mean:g}"):
            assert v.pop_stats()["value/diverging"] == 1.0


def _rig(net: torch.nn.Module, bias: float) -> None:
    """Make a network's output ``bias`` everywhere (its last layer's weights zeroed)."""
    last = [m for m in net.modules() if isinstance(m, torch.nn.Linear)][-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.fill_(bias)


@pytest.mark.parametrize("clip", [True, False])
@pytest.mark.parametrize("bias", [1e3, -1e3])
def test_bootstrapped_values_are_clipped_to_the_reward_range(clip, bias):
    # a never-terminating chain, rewards x / 4 in [0, 1]: every discounted return at gamma 0.9
    # is in [0, 10]; target networks that say +-1000 everywhere bootstrap only inside that range
    task = Task(env_id="loop", obs_dim=1, action_dim=1,
                reward_fn=lambda o, a, n: o[..., 0] / 4)
    x, a, nxt = chain_data()
    for lam in (1.0, 0.0):  # TD(lambda) targets before the steps, TD(0) inside them
        cfg = ValueConfig(terminal_value="td", value_discount=0.9, value_lambda=lam,
                          value_clip=clip)
        td = TDValueLearner(task, -ONE, ONE, cfg, seed=0)
        td.add(x, a, nxt)
        assert td.value_range == pytest.approx((0.0, 10.0))
        _rig(td.target_net, bias)
        td._prepare_update()
        target = td._critic_target({k: v[: len(td)] for k, v in td._data.items()})
        inside = bool(((target >= 0) & (target <= 10 + 1e-5)).all())
        assert inside == clip, (lam, float(target.min()), float(target.max()))
    sac = SACValueLearner(task, -ONE, ONE, ValueConfig(terminal_value="sac", value_discount=0.9,
                                                       value_clip=clip), seed=0)
    sac.add(x, a, nxt)
    for critic in sac.target_critics:
        _rig(critic, bias)
    batch = {k: v[: len(sac)] for k, v in sac._data.items()}
    target = sac._critic_target(batch)
    # the soft value widens the range by the entropy bonus: alpha = 1 and |log pi| < 5 here
    assert bool((target.abs() < 100).all()) == clip, (float(target.min()), float(target.max()))


def test_truncated_episodes_keep_the_value_in_range():
    # the swing-up's random episodes (40 steps, truncated, rewards in [0, 0.1]): each bootstraps
    # once, at a state the value never trains on, and unclipped TD(lambda = 1) targets there
    # went below -1 within 4 episodes (measured: -3 by episode 3, and PETS's own runs ran to
    # 3e5); clipped, every target stays in [0, max r / (1 - gamma)]
    from torchrl_mbrl.envs import get_task, make_env

    env_id = "mbrl/CartPoleSwingUp-v0"
    lows = {}
    for clip in (True, False):
        env = make_env(env_id, seed=0)
        env.action_space.seed(0)
        low, high = (torch.as_tensor(b, dtype=torch.float32)
                     for b in (env.action_space.low, env.action_space.high))
        v = TDValueLearner(get_task(env_id), low, high,
                           ValueConfig(terminal_value="td", value_clip=clip), seed=0)
        lo = hi = 0.0
        for episode in range(4):
            obs, _ = env.reset(seed=episode)
            rows, done = [], False
            while not done:
                action = env.action_space.sample()
                nxt, _, terminated, truncated, _ = env.step(action)
                rows.append((obs, action, nxt))
                obs, done = nxt, terminated or truncated
            v.add(*(torch.as_tensor(np.stack(c), dtype=torch.float32) for c in zip(*rows)))
            v.update()
            target = v._data["target"][: len(v)]
            lo, hi = min(lo, float(target.min())), max(hi, float(target.max()))
        lows[clip] = lo
        if clip:
            assert lo >= 0.0 and hi <= v.value_range[1] + 1e-5
    assert lows[False] < -1.0, lows  # the failure the clip prevents


def test_config_refuses_bad_settings():
    with pytest.raises(ValueError, match="terminal_value"):
        ValueConfig(terminal_value="mc")
    with pytest.raises(ValueError, match="value_discount"):
        ValueConfig(value_discount=1.0)
    assert make_value_learner(ValueConfig(), chain_task(), -ONE, ONE) is None


def _weights(agent: PETS) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in agent.value.state_dict().items()}


@pytest.mark.parametrize("kind", ["sac", "td"])
class TestPETSWithLearnedValue:
    def test_rows_planner_and_seeding(self, kind):
        cfg = dict(TINY, terminal_value=kind, max_episode_steps=8)
        a = PETS("Pendulum-v1", seed=0, **cfg).learn(2)
        b = PETS("Pendulum-v1", seed=0, **cfg).learn(2)
        assert a.planner.terminal_value is a.value and a.planner.discount == 0.99
        planned = [r for r in a.history if not r["random"]]
        for row in planned:
            assert row["value/updates"] > 0 and row["value/critic_loss"] >= 0
            assert 0.0 <= row["value/terminal_share"] <= 1.0
            assert "value/terminal_value" in row
        # utd 2 per stored transition, paid before each planned action (the first pays all of
        # the random episode's): all but the last step's are paid
        assert a.value.num_updates + a.value.owed_updates == 2 * a.env_steps
        assert a.value.owed_updates == 2
        assert [r["return"] for r in a.history] == [r["return"] for r in b.history]
        for k, w in _weights(a).items():
            torch.testing.assert_close(w, _weights(b)[k], rtol=0, atol=0)

    def test_resume_is_the_uninterrupted_run(self, kind, tmp_path):
        cfg = dict(TINY, terminal_value=kind, max_episode_steps=8)
        whole = PETS("Pendulum-v1", seed=3, **cfg).learn(3)
        part = PETS("Pendulum-v1", seed=3, out_dir=tmp_path / "run", **cfg).learn(1)
        del part
        resumed = PETS.load(tmp_path / "run").learn(2)
        assert [r["return"] for r in resumed.history] == [r["return"] for r in whole.history]
        assert resumed.value.num_updates == whole.value.num_updates
        for k, w in _weights(whole).items():
            torch.testing.assert_close(w, _weights(resumed)[k], rtol=0, atol=0)


def test_baseline_pets_is_unchanged_by_the_extension():
    a = PETS("Pendulum-v1", seed=0, max_episode_steps=6, **TINY).learn(1)
    assert a.value is None and a.planner.terminal_value is None and a.planner.discount == 1.0
    assert not any(k.startswith("value/") for r in a.history for k in r)
    assert PETSConfig().value.terminal_value == "none"


def test_given_value_function():
    calls = []

    def v(obs: torch.Tensor) -> torch.Tensor:
        calls.append(obs.shape)
        return torch.zeros(obs.shape[:-1])

    a = PETS("Pendulum-v1", seed=0, max_episode_steps=4, value_function=v, value_discount=0.9,
             **TINY).learn(1)
    assert a.planner.terminal_value is v and a.planner.discount == 0.9 and calls
    assert a.history[-1]["value/terminal_value"] == 0.0
    with pytest.raises(ValueError, match="both value_function"):
        PETS("Pendulum-v1", value_function=v, terminal_value="td", **TINY)


def test_cli_flag(tmp_path):
    from torchrl_mbrl import cli

    out = tmp_path / "run"
    cli.main(["train", "pets", "--env", "Pendulum-v1", "--seed", "0", "--episodes", "1",
              "--terminal-value", "td", "--max-episode-steps", "4", "--ensemble-size", "2",
              "--elites", "2", "--horizon", "3", "--candidates", "8", "--top-candidates", "2",
              "--particles", "1", "--no-progress", "--out", str(out)])
    agent = PETS.load(out)
    assert agent.config.value.terminal_value == "td" and agent.value is not None
    assert "value/critic_loss" in agent.history[-1]
