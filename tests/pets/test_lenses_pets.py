"""PETS's three lenses: every planned row carries the keys, the values that can be checked
are right, and computing them changes nothing about the run."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch

from torchrl_mbrl.diagnostics.lenses import LENS_KEYS, OPEN_LOOP_HORIZONS, lens_keys
from torchrl_mbrl.envs import ModelEnv, get_task
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets import PETS
from torchrl_mbrl.planners import PETSPlanner

TINY = dict(
    num_members=3, num_elites=3, hidden_sizes=(32,), planning_horizon=5, optim_steps=2,
    num_candidates=16, top_k=4, num_particles=3, progress=False, max_epochs=5,
    trainer_kwargs={"min_steps": 0}, holdout_ratio=0.2,
)
ENV = "mbrl/CartPoleSwingUp-v0"
STEPS = 12  # open-loop horizons 1, 5 and 10 fit in an episode; 25 does not
TIMINGS = ("lens_time_s", "plan_ms", "fit_time_s", "cpu_time_s", "wall_time_s")


def _expected_keys(steps: int) -> set[str]:
    too_long = {f"fidelity/open_loop_rmse_h{h}" for h in OPEN_LOOP_HORIZONS if h > steps}
    return set(LENS_KEYS) - too_long


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> PETS:
    out = tmp_path_factory.mktemp("pets") / "run"
    return PETS(ENV, seed=0, max_episode_steps=STEPS, out_dir=out, **TINY).learn(2)


class TestPETSLensRows:
    def test_planned_rows_carry_every_key_random_rows_none(self, run: PETS) -> None:
        random_row, *planned = run.history
        assert random_row["random"] and lens_keys(random_row) == []
        assert len(planned) == 2
        for row in planned:
            assert row["length"] == STEPS  # the swing-up does not end within 12 steps
            assert set(lens_keys(row)) == _expected_keys(STEPS)

    def test_keys_reach_progress_csv(self, run: PETS) -> None:
        assert run.out_dir is not None
        with (Path(run.out_dir) / "progress.csv").open() as f:
            rows = list(csv.DictReader(f))
        assert _expected_keys(STEPS) <= set(rows[0])
        assert rows[0]["decision/exploitation_gap"] == ""  # the random episode
        assert len(rows) == len(run.history) == 3  # a random episode, two planned
        for row, logged in zip(rows[1:], run.history[1:], strict=True):
            for key in _expected_keys(STEPS):
                assert math.isclose(float(row[key]), logged[key], rel_tol=1e-9), key

    def test_checkable_values(self, run: PETS) -> None:
        for row in run.history[1:]:
            assert row["decision/realised_return"] == row["return"]
            assert row["decision/exploitation_gap"] == pytest.approx(
                row["decision/predicted_return"] - row["decision/realised_return"]
            )
            # holdout keys are the refit's own holdout scores (standardised units)
            assert row["fidelity/holdout_nll"] == row["holdout_nll"]
            assert row["fidelity/holdout_mse"] == row["holdout_mse"]
            for key in ("uncertainty/coverage_50", "uncertainty/coverage_90",
                        "decision/off_support_fraction"):
                assert 0.0 <= row[key] <= 1.0, key
            assert row["uncertainty/coverage_50"] <= row["uncertainty/coverage_90"]
            assert row["uncertainty/sharpness"] > 0 and row["fidelity/fresh_mse"] > 0
            assert -1.0 <= row["uncertainty/error_rank_corr"] <= 1.0
            assert 0.0 <= row["lens_time_s"] < row["wall_time_s"]
            # the whole-horizon plan returns (not lens keys): windows of H = 5 real rewards
            assert row["plan_return_gap"] == pytest.approx(
                row["plan_return_predicted"] - row["plan_return_realised"]
            )
            # swing-up rewards lie in (0, 1]: a 5-step window's sum is at most the episode's
            assert 0.0 < row["plan_return_realised"] <= min(5.0, row["return"])

    def test_fresh_lens_scores_the_model_before_its_refit(self, run: PETS) -> None:
        # The last row's fresh MSE is the model fitted after episode 1 scored on episode 2's
        # transitions; recompute it from a model rebuilt from the checkpointed data.
        again = PETS(ENV, seed=0, max_episode_steps=STEPS, **TINY).learn(1)
        obs, act, nxt = run.dataset()
        assert torch.equal(again.dataset()[0], obs[: 2 * STEPS])
        from torchrl_mbrl.diagnostics.lenses import model_lens_metrics

        fresh = model_lens_metrics(again.model, obs[2 * STEPS :], act[2 * STEPS :],
                                   nxt[2 * STEPS :])
        assert fresh["fidelity/fresh_mse"] == pytest.approx(
            run.history[2]["fidelity/fresh_mse"], rel=1e-6
        )


def test_lenses_do_not_change_the_run() -> None:
    on = PETS(ENV, seed=3, max_episode_steps=6, **TINY).learn(2)
    off = PETS(ENV, seed=3, max_episode_steps=6, lenses=False, **TINY).learn(2)
    assert [r["return"] for r in on.history] == [r["return"] for r in off.history]
    assert all(lens_keys(r) == [] for r in off.history)
    for a, b in zip(on.dataset(), off.dataset(), strict=True):
        assert torch.equal(a, b)
    for (name, a), b in zip(on.model.state_dict().items(), off.model.state_dict().values(),
                            strict=True):
        assert torch.equal(a, b), name
    for ga, gb in ((on.model.generator, off.model.generator),
                   (on.model_env.generator, off.model_env.generator),
                   (on.planner.generator, off.planner.generator)):
        assert torch.equal(ga.get_state(), gb.get_state())


def test_lens_values_survive_save_and_load(tmp_path: Path) -> None:
    ref = PETS(ENV, seed=1, max_episode_steps=6, **TINY).learn(2)
    first = PETS(ENV, seed=1, max_episode_steps=6, **TINY).learn(1)
    first.save(tmp_path / "agent.pt")
    resumed = PETS.load(tmp_path / "agent.pt").learn(1)
    # the random row, the planned row before the save and the one after it, in both
    assert len(resumed.history) == len(ref.history) == 3
    for a, b in zip(resumed.history, ref.history, strict=True):
        assert {k: v for k, v in a.items() if k not in TIMINGS} == {
            k: v for k, v in b.items() if k not in TIMINGS
        }


def test_mid_episode_refits_keep_the_decision_lens() -> None:
    agent = PETS(ENV, seed=0, max_episode_steps=10, retrain_every_steps=4, **TINY).learn(1)
    row = agent.history[1]
    assert row["mid_episode_fits"] == 2
    assert math.isfinite(row["decision/predicted_return"])
    assert row["decision/realised_return"] == row["return"]


class TestEvaluatePlan:
    @pytest.fixture()
    def planner(self) -> PETSPlanner:
        task = get_task("Pendulum-v1")
        model = DynamicsModel(3, 1, task=task, num_members=3, num_elites=2, hidden_sizes=(16,),
                              seed=0)
        g = torch.Generator().manual_seed(0)
        obs = torch.randn(64, 3, generator=g)
        act = 2 * torch.rand(64, 1, generator=g) - 1
        model.fit(obs, act, obs + 0.1 * act, max_epochs=3)
        menv = ModelEnv(model, task, action_low=-2.0, action_high=2.0, seed=0,
                        propagation="expectation")
        return PETSPlanner(menv, planning_horizon=4, optim_steps=2, num_candidates=12, top_k=3,
                           num_particles=4, propagation="expectation", seed=0)

    def test_first_step_is_the_emitted_action_and_its_predicted_reward(
        self, planner: PETSPlanner
    ) -> None:
        from tensordict import TensorDict

        obs = torch.tensor([0.3, -0.9, 0.5])
        action = planner(TensorDict({"observation": obs}, []))["action"]
        ev = planner.evaluate_plan(obs, generator=torch.Generator().manual_seed(5))
        assert ev.states.shape == (1, 4, 5, 3) and ev.rewards.shape == (1, 4, 4)
        torch.testing.assert_close(ev.actions[0, 0], action)
        torch.testing.assert_close(ev.states[0, :, 0], obs.expand(4, 3))
        # "expectation" propagates the elites' mean: the first reward is the task's reward of
        # the model's mean next state under the emitted action
        model_env = planner.env
        nxt = model_env.dynamics_model.predict(obs[None], action[None]).next_obs_mean
        expected = model_env.task.reward(obs[None], action[None], nxt)
        torch.testing.assert_close(ev.first_reward, expected.float(), rtol=1e-5, atol=1e-5)
        assert ev.predicted_return.shape == (1,)

    def test_its_own_generator_leaves_the_planners_streams(self, planner: PETSPlanner) -> None:
        from tensordict import TensorDict

        planner.propagation = "tsinf"
        planner(TensorDict({"observation": torch.zeros(3)}, []))
        before = [g.get_state() for g in (planner.generator, planner.env.generator,
                                          planner.env.dynamics_model.generator)]
        planner.evaluate_plan(torch.zeros(3), generator=torch.Generator().manual_seed(1))
        after = [g.get_state() for g in (planner.generator, planner.env.generator,
                                         planner.env.dynamics_model.generator)]
        assert all(torch.equal(a, b) for a, b in zip(before, after))

    def test_refuses_without_a_plan(self, planner: PETSPlanner) -> None:
        with pytest.raises(ValueError, match="no plan yet"):
            planner.evaluate_plan(torch.zeros(3))
