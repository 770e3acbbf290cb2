"""ModelEnv and PETSPlanner as TorchRL citizens (issue 11).

Specs and state under transforms, ``check_env_specs`` on the registered tasks, batch sizes,
dtypes, goal envs from a plain ``GymEnv``, TorchRL's own planners over ``ModelEnv``, this
project's versions of TorchRL's model-based env / planner / world-model env tests, and a
collector pipeline. Models are small and unfitted unless a test needs a learned one.
"""

from __future__ import annotations

import re

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import LazyTensorStorage, ReplayBuffer, TensorDictReplayBuffer
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    GymEnv,
    InitTracker,
    ObservationNorm,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import check_env_specs

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.envs import FlattenGoal, ModelEnv, Task, get_task
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner

TASK_IDS = ["Pendulum-v1", "InvertedPendulum-v5", "FetchReachDense-v4"]
BATCH_SIZES = [(), (4,), (2, 3)]


def tiny_model(task: Task, seed: int = 0, device: str | torch.device = "cpu") -> DynamicsModel:
    return DynamicsModel(task.obs_dim, task.action_dim, task=task, num_members=3, num_elites=2,
                         hidden_sizes=(16,), seed=seed, device=device)


def task_env(task_id: str, batch_size=(), seed: int = 0, starts: bool = True,
             **kwargs) -> ModelEnv:
    """A ModelEnv for a registered task; ``starts``: with 8 random ``initial_obs`` rows."""
    task = get_task(task_id)
    if starts:
        kwargs["initial_obs"] = torch.randn(8, task.obs_dim,
                                            generator=torch.Generator().manual_seed(seed))
    return ModelEnv(tiny_model(task, seed), task, action_low=-1.0, action_high=1.0,
                    batch_size=batch_size, seed=seed, **kwargs)


def transform(name: str):
    return {
        "StepCounter": StepCounter,
        "InitTracker": InitTracker,
        "RewardSum": RewardSum,
        # the inverse keeps the model's state in env units (see ModelEnv's docstring)
        "ObservationNorm": lambda: ObservationNorm(
            loc=0.5, scale=2.0, in_keys=["observation"], in_keys_inv=["observation"]
        ),
    }[name]()


class NegateReward(Transform):
    """A reward transform that flips the objective (for the "transforms are honoured" test)."""

    def _apply_transform(self, reward: torch.Tensor) -> torch.Tensor:
        return -reward


def toy_task(terminate_above: float | None = None) -> Task:
    def reward(obs, action, next_obs):
        return -(next_obs**2).sum(-1) - 0.1 * (action**2).sum(-1)

    def termination(obs, action, next_obs):
        return next_obs[..., 0] > terminate_above

    return Task("toy-linear", 2, 1, reward, termination if terminate_above is not None else None)


@pytest.fixture(scope="module")
def toy_model() -> DynamicsModel:
    # x' = x + 0.1 [a, x_0]: the first action pushes x_0 directly.
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(600, 2, generator=g)
    act = torch.rand(600, 1, generator=g) * 2 - 1
    next_obs = obs + 0.1 * torch.cat([act, obs[:, :1]], -1) + 0.01 * torch.randn(600, 2,
                                                                                 generator=g)
    model = DynamicsModel(2, 1, task=toy_task(), num_members=4, num_elites=3,
                          hidden_sizes=(32, 32), seed=0, trainer_kwargs={"max_epochs": 30})
    model.fit(obs, act, next_obs)
    return model


def toy_env(model: DynamicsModel, seed: int = 0, **kwargs) -> ModelEnv:
    task = kwargs.pop("task", toy_task())
    return ModelEnv(model, task, action_low=-1.0, action_high=1.0, seed=seed, **kwargs)


def small_planner(env, seed: int = 0, **kwargs) -> PETSPlanner:
    args = dict(planning_horizon=5, optim_steps=2, num_candidates=24, top_k=4, num_particles=3,
                seed=seed)
    args.update(kwargs)
    return PETSPlanner(env, **args)


# --------------------------------------------------------------------------------------------
class TestCheckEnvSpecs:
    """The issue's "done when": every task x batch size x transform passes check_env_specs."""

    @pytest.mark.parametrize("task_id", TASK_IDS)
    @pytest.mark.parametrize("batch_size", BATCH_SIZES)
    @pytest.mark.parametrize(
        "name", [None, "StepCounter", "InitTracker", "RewardSum", "ObservationNorm"]
    )
    def test_check_env_specs(self, task_id, batch_size, name) -> None:
        env = task_env(task_id, batch_size)
        if name is not None:
            env = TransformedEnv(env, transform(name))
        check_env_specs(env)  # start states from initial_obs
        start = TensorDict({"observation": torch.ones(*batch_size, env.observation_spec[
            "observation"].shape[-1])}, batch_size)
        check_env_specs(env, tensordict=env.reset(start))

    @pytest.mark.parametrize("batch_size", BATCH_SIZES)
    def test_check_env_specs_with_plain_start_observation(self, batch_size) -> None:
        # item 5: a tensordict holding only start observations (no reset) used to fail with
        # "The sets of keys in the tensordicts to stack are exclusive".
        env = task_env("Pendulum-v1", batch_size, starts=False)
        check_env_specs(env, tensordict=TensorDict({"observation": torch.zeros(
            *batch_size, 3)}, batch_size))

    def test_state_spec_declares_observation_and_member(self) -> None:
        env = task_env("Pendulum-v1", (4,))
        assert set(env.state_spec.keys()) == {"observation", "member"}
        assert env.state_spec["observation"].shape == (4, 3)
        assert env.state_spec["member"].dtype == torch.long


class TestModelEnvState:
    def test_transforms_keep_given_start_observation(self) -> None:
        # item 1: StepCounter used to drop the start states (state_spec was empty).
        for name in ("StepCounter", "InitTracker", "RewardSum"):
            env = TransformedEnv(task_env("Pendulum-v1", (2,), starts=False), transform(name))
            start = torch.tensor([[0.3, -0.2, 0.1], [1.0, 0.0, 2.0]])
            members = torch.tensor([0, 1])
            td = env.reset(TensorDict({"observation": start, "member": members}, [2]))
            torch.testing.assert_close(td["observation"], start)
            assert torch.equal(td["member"], members)

    def test_transformed_rollout_equals_plain_rollout(self, toy_model) -> None:
        start = TensorDict({"observation": torch.tensor([[0.5, 0.1], [-0.3, 0.2]])}, [2])

        def policy(td):
            return td.set("action", torch.full((*td.batch_size, 1), 0.5))

        plain, counted = toy_env(toy_model), TransformedEnv(toy_env(toy_model), StepCounter())
        a = plain.rollout(4, policy, tensordict=plain.reset(start.clone()), auto_reset=False)
        b = counted.rollout(4, policy, tensordict=counted.reset(start.clone()), auto_reset=False)
        torch.testing.assert_close(a["next", "observation"], b["next", "observation"])
        assert b["next", "step_count"][:, -1].squeeze(-1).tolist() == [4, 4]

    def test_step_casts_float64_observations(self, toy_model) -> None:
        # item 3
        env = toy_env(toy_model)
        obs = torch.tensor([[0.5, 0.1]], dtype=torch.float64)
        env.set_seed(1)
        out64 = env.step(env.reset(TensorDict({"observation": obs.float()}, [1])).set(
            "observation", obs).set("action", torch.zeros(1, 1, dtype=torch.float64)))
        env.set_seed(1)
        out32 = env.step(env.reset(TensorDict({"observation": obs.float()}, [1])).set(
            "action", torch.zeros(1, 1)))
        assert out64["next", "observation"].dtype == torch.float32
        torch.testing.assert_close(out64["next", "observation"], out32["next", "observation"])

    def test_missing_observation_is_a_clear_error(self, toy_model) -> None:
        # item 6: used to be AttributeError: 'NoneType' object has no attribute 'shape'
        env = toy_env(toy_model)
        with pytest.raises(KeyError, match="needs the current state under 'observation'"):
            env.step(TensorDict({"action": torch.zeros(1)}, []))

    @pytest.mark.skipif(torch.cuda.is_available(), reason="needs a CPU-only torch")
    def test_unavailable_device_is_a_clear_error(self, toy_model) -> None:
        # item 8: used to fail inside torch.Generator with an unrelated message
        with pytest.raises(ValueError, match="'cuda' is not available"):
            toy_env(toy_model, device="cuda")

    def test_model_on_another_device_is_refused(self, toy_model) -> None:
        with pytest.raises(ValueError, match="move the model first"):
            toy_env(toy_model, device="meta")

    def test_initial_obs_start_states(self, toy_model) -> None:
        starts = torch.tensor([[0.1, 0.2], [0.3, 0.4], [0.5, 0.6]])
        env = toy_env(toy_model, initial_obs=starts, batch_size=(5,))
        td = env.reset()
        assert td["observation"].shape == (5, 2)
        assert all(any(torch.equal(row, s) for s in starts) for row in td["observation"])
        roll = env.rollout(3)
        assert roll["next", "observation"].shape == (5, 3, 2)
        with pytest.raises(ValueError, match="initial_obs must be"):
            toy_env(toy_model, initial_obs=torch.zeros(3))
        with pytest.raises(NonFiniteError):
            toy_env(toy_model, initial_obs=torch.tensor([[float("nan"), 0.0]]))

    def test_non_finite_model_output_is_refused(self, toy_model) -> None:
        # issue 16 item 4: a NaN model used to step silently
        task = get_task("Pendulum-v1")
        model = tiny_model(task)
        with torch.no_grad():
            next(model.ensemble.parameters()).fill_(float("nan"))
        env = ModelEnv(model, task, action_low=-2.0, action_high=2.0,
                       initial_obs=torch.zeros(1, 3))
        with pytest.raises(NonFiniteError, match="non-finite next observation or reward"):
            env.rollout(2)

    def test_done_rows_under_transforms_restart_from_initial_obs(self, toy_model) -> None:
        # A bare ModelEnv keeps terminated rows absorbing (test_model_env); a TransformedEnv's
        # rollout uses TorchRL's maybe_reset, which restarts them from fresh start states.
        starts = torch.tensor([[-2.0, 0.0], [-1.5, 0.0]])
        env = TransformedEnv(toy_env(toy_model, task=toy_task(terminate_above=0.5),
                                     initial_obs=starts), StepCounter())
        td = env.reset(TensorDict({"observation": torch.tensor([[2.0, 0.0], [-2.0, 0.0]])}, [2]))
        roll = env.rollout(3, auto_reset=False, tensordict=td, break_when_any_done=False)
        assert roll["next", "terminated"][0, 0].all() and not roll["next", "terminated"][1].any()
        restarted = roll["observation"][0, 1]
        assert any(torch.equal(restarted, s) for s in starts)
        assert int(roll["step_count"][0, 1]) == 0

    def test_elite_ids_and_world_model(self, toy_model) -> None:
        env = toy_env(toy_model)
        assert torch.equal(env.elite_ids, toy_model.elite_indices)
        # ModelBasedEnvBase's world_model is the dynamics model itself, not a second object
        assert env.world_model is toy_model


# --------------------------------------------------------------------------------------------
class TestPETSPlannerOverTorchRL:
    def test_transform_on_model_env_is_honoured(self, toy_model) -> None:
        # item 2: a reward-negating transform used to leave the plan unchanged
        obs = TensorDict({"observation": torch.tensor([1.0, 0.0])}, [])
        kw = dict(planning_horizon=6, optim_steps=3, num_candidates=64, top_k=8)
        plain = small_planner(toy_env(toy_model), **kw)(obs.clone())["action"]
        negate = NegateReward(in_keys=["reward"], out_keys=["reward"])
        negated_env = TransformedEnv(toy_env(toy_model), negate)
        planner = small_planner(negated_env, **kw)
        negated = planner(obs.clone())["action"]
        assert float(plain) < -0.3 and float(negated) > 0.3, (plain, negated)
        assert planner.last_info["path"] == "rollout"

    def test_identity_transform_plans_the_same_as_the_fast_path(self, toy_model) -> None:
        obs = TensorDict({"observation": torch.tensor([[0.4, -0.1], [-0.2, 0.3]])}, [2])
        fast = small_planner(toy_env(toy_model, seed=5), seed=1)
        stack = Compose(StepCounter(), InitTracker(), RewardSum())
        general = small_planner(TransformedEnv(toy_env(toy_model, seed=5), stack), seed=1)
        bare = small_planner(TransformedEnv(toy_env(toy_model, seed=5)), seed=1)
        a = fast(obs.clone())["action"]
        b = general(obs.clone())["action"]
        assert fast.last_info["path"] == bare.last_info.get("path", "step_tensors")
        assert general.last_info["path"] == "rollout"
        torch.testing.assert_close(a, b)
        torch.testing.assert_close(bare(obs.clone())["action"], a)

    @pytest.mark.parametrize("transformed", [False, True])
    def test_batch_sized_model_env(self, toy_model, transformed) -> None:
        # item 4: action_dim was read as the batch size (4)
        env = toy_env(toy_model, batch_size=(4,))
        if transformed:
            # TorchRL steps a batch-sized env only with tensordicts of exactly its batch size
            with pytest.raises(ValueError, match=re.escape("ModelEnv with batch_size=()")):
                small_planner(TransformedEnv(env, StepCounter()))
            env = TransformedEnv(toy_env(toy_model), StepCounter())
        planner = small_planner(env)
        assert planner.action_dim == 1
        out = planner(TensorDict({"observation": torch.randn(4, 2)}, [4]))
        assert out["action"].shape == (4, 1) and (out["action"].abs() <= 1).all()
        out = planner(TensorDict({"observation": torch.randn(2, 3, 2)}, [2, 3]))
        assert out["action"].shape == (2, 3, 1)

    def test_propagation_mismatch_on_the_rollout_path_is_refused(self, toy_model) -> None:
        env = TransformedEnv(toy_env(toy_model, propagation="ts1"), StepCounter())
        with pytest.raises(ValueError, match="own propagation='ts1'"):
            small_planner(env, propagation="tsinf")
        small_planner(env, propagation="ts1")  # matching is fine

    def test_separate_real_and_model_observation_keys(self, toy_model) -> None:
        # item 7 (second half): the real env's key was looked up in the model env's spec
        planner = small_planner(toy_env(toy_model), observation_key="state")
        out = planner(TensorDict({"state": torch.tensor([1.0, 0.0])}, []))
        assert out["action"].shape == (1,)
        with pytest.raises(ValueError, match="has no observation 'flat'"):
            small_planner(toy_env(toy_model), model_observation_key="flat")

    def test_goal_env_from_plain_gym_env(self) -> None:
        # item 7: GymEnv("FetchReachDense-v4") gives the 10-dim "observation" part only
        pytest.importorskip("gymnasium_robotics")
        import gymnasium_robotics  # noqa: F401  (registers the Fetch envs)

        model_env = task_env("FetchReachDense-v4", starts=False)
        real = TransformedEnv(GymEnv("FetchReachDense-v4"), FlattenGoal())
        real.set_seed(0)
        raw = GymEnv("FetchReachDense-v4")
        raw.set_seed(0)
        parts = raw.reset()
        flat = real.reset()["observation"]
        expected = torch.cat([parts["observation"], parts["achieved_goal"],
                              parts["desired_goal"]], -1)
        torch.testing.assert_close(flat, expected)  # make_env's order, not sorted keys
        with pytest.raises(ValueError, match="FlattenGoal"):
            small_planner(model_env)(raw.reset())
        roll = real.rollout(2, small_planner(model_env))
        assert roll["action"].shape == (2, 4) and (roll["action"].abs() <= 1).all()
        # CatTensors to another key, named by observation_key
        other = TransformedEnv(GymEnv("FetchReachDense-v4"), CatTensors(
            in_keys=["observation", "achieved_goal", "desired_goal"], out_key="flat",
            del_keys=False, sort=False))
        assert other.rollout(1, small_planner(model_env, observation_key="flat"))[
            "action"].shape == (1, 4)

    def test_nonfinite_scores_raise_or_fall_back(self) -> None:
        # issue 16 item 4: NaN weights used to give finite, plausible actions silently
        task = get_task("Pendulum-v1")
        model = tiny_model(task)
        with torch.no_grad():
            next(model.ensemble.parameters()).fill_(float("nan"))
        env = ModelEnv(model, task, action_low=-2.0, action_high=2.0)
        obs = TensorDict({"observation": torch.tensor([1.0, 0.0, 0.0])}, [])
        with pytest.raises(NonFiniteError, match="every candidate's score was non-finite"):
            small_planner(env)(obs)
        planner = small_planner(env, on_nonfinite="previous_plan")
        planner._plan = torch.full((1, 5, 1), 0.5)
        with pytest.warns(RuntimeWarning, match="previous plan"):
            action = planner(obs)["action"]
        assert float(action) == pytest.approx(1.0)  # step 1 of the previous plan, env units
        assert planner.last_info["fallback_rows"] == 1
        with pytest.raises(ValueError, match="on_nonfinite"):
            small_planner(env, on_nonfinite="ignore")


class TestTorchRLPlannersOverModelEnv:
    def test_torchrl_cem_planner(self, toy_model) -> None:
        from torchrl.modules.planners import CEMPlanner

        env = toy_env(toy_model)
        planner = CEMPlanner(env, planning_horizon=5, optim_steps=3, num_candidates=32, top_k=4)
        td = env.reset(TensorDict({"observation": torch.tensor([1.0, 0.0])}, []))
        for seed in range(3):  # torchrl's CEM samples from the global RNG: fix it, not the order
            torch.manual_seed(seed)
            action = planner(td.clone())["action"]
            assert action.shape == (1,) and env.action_spec.is_in(action)
            assert float(action) < 0  # pushes x_0 towards 0

    def test_torchrl_cem_planner_drives_a_float64_gym_env(self) -> None:
        # item 3: "Input dtypes must be the same" as the policy of GymEnv(InvertedPendulum-v5)
        from torchrl.modules.planners import CEMPlanner

        env = task_env("InvertedPendulum-v5", starts=False)
        planner = CEMPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=8, top_k=2)
        real = GymEnv("InvertedPendulum-v5")
        assert real.observation_spec["observation"].dtype == torch.float64
        roll = real.rollout(3, planner, break_when_any_done=False)
        assert roll["action"].shape == (3, 1)

    def test_torchrl_mppi_planner(self, toy_model) -> None:
        from torchrl.modules import ValueOperator
        from torchrl.modules.planners import MPPIPlanner
        from torchrl.objectives.value import TDLambdaEstimator

        env = toy_env(toy_model)
        value = ValueOperator(torch.nn.Linear(2, 1), in_keys=["observation"])
        estimator = TDLambdaEstimator(gamma=0.99, lmbda=0.95, value_network=value)
        planner = MPPIPlanner(env, estimator, temperature=1.0, planning_horizon=4,
                              optim_steps=2, num_candidates=16, top_k=4)
        td = env.reset(TensorDict({"observation": torch.randn(3, 2)}, [3]))
        out = planner(td.clone())
        assert out["action"].shape == (3, 1) and env.action_spec.is_in(out["action"][0])


# --------------------------------------------------------------------------------------------
# This project's versions of TorchRL's model-based env, planner and world-model env tests.
class TestModelBasedEnvContract:
    def test_mb_rollout(self) -> None:
        env = task_env("Pendulum-v1", (10,))
        check_env_specs(env)
        roll = env.rollout(max_steps=20)
        expected = {("next", k) for k in (*env.observation_spec.keys(), "reward", "done",
                                          "terminated")}
        expected |= set(env.full_action_spec.keys()) | set(env.full_state_spec.keys())
        expected |= {"done", "terminated", "next"}
        assert set(roll.keys(True)) == expected
        assert roll["next", "observation"].shape == (10, 20, 3)

    def test_mb_env_batch_lock(self) -> None:
        env = task_env("Pendulum-v1", (10,))
        assert not env.batch_locked
        with pytest.raises(RuntimeError, match="batch_locked is a read-only property"):
            env.batch_locked = False
        td = env.reset()
        td["action"] = env.full_action_spec[env.action_key].rand()
        env.step(td)
        locked = re.escape("Expected a tensordict with shape==env.batch_size")
        with pytest.raises(RuntimeError, match=locked):
            env.step(td.unsqueeze(-1).expand(10, 2).reshape(-1).to_tensordict())
        env = task_env("Pendulum-v1", ())
        td = env.reset()
        td["action"] = env.full_action_spec[env.action_key].rand()
        env.step(td)
        out = env.step(td.expand(2).clone())  # an unbatched env takes any leading batch
        assert out["next", "observation"].shape == (2, 3)

    @pytest.mark.parametrize("batch_size", [3, 5])
    @pytest.mark.parametrize("optimizer", ["cem", "icem"])
    def test_planner_leaves_inputs_alone(self, batch_size, optimizer) -> None:
        env = task_env("InvertedPendulum-v5")
        planner = small_planner(env, optimizer=optimizer)
        td = env.reset(TensorDict(batch_size=[batch_size]))
        before = td.clone()
        td = planner(td)
        assert td["action"].shape[-1:] == env.action_spec.shape
        assert env.action_spec.is_in(td["action"][0])
        for key in before.keys():
            assert torch.equal(td[key], before[key])

    def test_world_model_env_rollouts(self, toy_model) -> None:
        env = toy_env(toy_model, task=toy_task(terminate_above=0.5))
        start = env.reset(TensorDict({"observation": torch.tensor([[0.0, 0.0], [0.1, 0.0],
                                                                   [-0.1, 0.0]])}, [3]))

        def policy(td):
            return td.set("action", torch.ones(*td.batch_size, 1))

        roll = env.rollout(5, policy, tensordict=start.clone(), auto_reset=False,
                           break_when_any_done=False)
        assert roll.shape == (3, 5) and ("next", "reward") in roll.keys(True)
        # the termination function stops a rollout that breaks on done
        early = env.rollout(50, policy, tensordict=start.clone(), auto_reset=False)
        assert early.shape[1] < 50 and early["next", "done"][:, -1].any()
        # imagined rollouts go straight into a replay buffer
        rb = TensorDictReplayBuffer(storage=LazyTensorStorage(100))
        rb.extend(roll.reshape(-1))
        assert len(rb) == 15
        # without start states or initial_obs, reset refuses
        with pytest.raises(ValueError, match="initial_obs"):
            env.reset()


def test_pipeline_gym_transforms_collector_serial_replay_buffer() -> None:
    from torchrl.collectors import Collector

    def make():
        return TransformedEnv(GymEnv("Pendulum-v1"), DoubleToFloat())

    env = TransformedEnv(SerialEnv(2, make), StepCounter())
    env.append_transform(InitTracker())
    env.append_transform(RewardSum())
    env.set_seed(0)
    planner = small_planner(task_env("Pendulum-v1"), planning_horizon=3, num_candidates=12)
    collector = Collector(env, planner, frames_per_batch=8, total_frames=16)
    rb = ReplayBuffer(storage=LazyTensorStorage(64))
    batches = 0
    for batch in collector:
        assert batch.batch_size == (2, 4)
        assert (batch["action"].abs() <= 2.0).all()
        rb.extend(batch.reshape(-1))
        batches += 1
    collector.shutdown()
    assert batches == 2 and len(rb) == 16
    sample = rb.sample(4)
    assert {"observation", "step_count", "is_init", "episode_reward"} <= set(sample.keys())
    assert planner.last_info["num_evaluated"] == 24
