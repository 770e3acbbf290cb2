"""ModelEnv: a torchrl ModelBasedEnvBase over a DynamicsModel (rollouts, members, termination)."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.envs.utils import check_env_specs

from torchrl_mbrl.envs import ModelEnv, Task
from torchrl_mbrl.models import DynamicsModel


def _toy_task(terminate_above: float | None = None) -> Task:
    def reward(obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor) -> torch.Tensor:
        return -(next_obs**2).sum(-1) - 0.1 * (action**2).sum(-1)

    def termination(
        obs: torch.Tensor, action: torch.Tensor, next_obs: torch.Tensor
    ) -> torch.Tensor:
        return next_obs[..., 0] > terminate_above

    return Task("toy-linear", 2, 1, reward, termination if terminate_above is not None else None)


def _fitted_model(device: torch.device, task: Task, seed: int = 0) -> DynamicsModel:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(600, 2, generator=g)
    act = torch.rand(600, 1, generator=g) * 2 - 1
    noise = 0.01 * torch.randn(600, 2, generator=g)
    next_obs = obs + 0.1 * torch.cat([act, obs[:, :1]], -1) + noise
    model = DynamicsModel(
        2,
        1,
        task=task,
        num_members=4,
        num_elites=3,
        hidden_sizes=(32, 32),
        device=device,
        seed=seed,
        trainer_kwargs={"max_epochs": 30},
    )
    model.fit(obs, act, next_obs)
    return model


class TestModelEnv:
    def test_rollout_batch_tsinf_keeps_member(self, device: torch.device) -> None:
        task = _toy_task()
        env = ModelEnv(_fitted_model(device, task), task, action_low=-1.0, action_high=1.0, seed=0)
        td = env.reset(TensorDict({"observation": torch.zeros(3, 8, 2)}, [3, 8], device=device))
        assert td["member"].shape == (3, 8)
        roll = env.rollout(5, auto_reset=False, tensordict=td, break_when_any_done=False)
        assert roll["next", "reward"].shape == (3, 8, 5, 1)
        assert roll["next", "observation"].shape == (3, 8, 5, 2)
        members = roll["next", "member"]
        assert (members == members[..., :1]).all()
        assert set(members.unique().tolist()) <= set(env.dynamics_model.elite_indices.tolist())

    def test_ts1_resamples_member_each_step(self, device: torch.device) -> None:
        task = _toy_task()
        env = ModelEnv(
            _fitted_model(device, task),
            task,
            action_low=-1.0,
            action_high=1.0,
            propagation="ts1",
            seed=0,
        )
        td = env.reset(TensorDict({"observation": torch.zeros(64, 2)}, [64], device=device))
        roll = env.rollout(4, auto_reset=False, tensordict=td, break_when_any_done=False)
        members = roll["next", "member"]
        assert (members != members[:, :1]).any(dim=1).float().mean() > 0.5

    def test_terminated_rows_stay_terminated(self, device: torch.device) -> None:
        task = _toy_task(terminate_above=0.5)
        env = ModelEnv(_fitted_model(device, task), task, action_low=-1.0, action_high=1.0, seed=0)
        # Row 0 starts past the threshold (terminates at step 1); row 1 stays well below.
        start = torch.tensor([[2.0, 0.0], [-2.0, 0.0]], device=device)
        td = env.reset(TensorDict({"observation": start}, [2], device=device))
        policy_action = torch.zeros(2, 1, device=device)

        def policy(td: TensorDict) -> TensorDict:
            return td.set("action", policy_action)

        roll = env.rollout(5, policy, auto_reset=False, tensordict=td, break_when_any_done=False)
        term = roll["next", "terminated"].squeeze(-1)
        assert term[0].all() and not term[1].any()
        obs0 = roll["next", "observation"][0]
        assert (obs0[1:] == obs0[:1]).all()  # frozen after the terminating step
        assert (roll["next", "reward"][0, 1:] == 0).all()
        assert (roll["next", "reward"][1] != 0).all()
        assert roll["next", "done"].squeeze(-1).equal(term)

    def test_step_tensors_matches_shapes_and_clamps(self, device: torch.device) -> None:
        task = _toy_task(terminate_above=0.5)
        model = _fitted_model(device, task)
        env = ModelEnv(model, task, action_low=-1.0, action_high=1.0, seed=0)
        obs = torch.zeros(5, 7, 2, device=device)
        member = model.sample_members((5, 7))
        big = torch.full((5, 7, 1), 50.0, device=device)
        env.set_seed(3)
        nxt, rew, term, mem = env.step_tensors(obs, big, member)
        assert nxt.shape == (5, 7, 2) and rew.shape == term.shape == mem.shape == (5, 7)
        assert term.dtype == torch.bool and torch.equal(mem, member)
        env.set_seed(3)
        nxt_one, _, _, _ = env.step_tensors(obs, torch.ones_like(big), member)
        # Same noise draws: the out-of-bounds action acts exactly as the bound.
        torch.testing.assert_close(nxt, nxt_one)
        torch.testing.assert_close(rew, task.reward(obs, torch.ones_like(big), nxt))
        _, _, _, redrawn = env.step_tensors(obs, big, member, propagation="ts1")
        assert not torch.equal(redrawn, member)
        done = torch.ones(5, 7, dtype=torch.bool, device=device)
        frozen, rew0, term0, _ = env.step_tensors(obs, big, member, done)
        assert torch.equal(frozen, obs) and (rew0 == 0).all() and term0.all()

    def test_reset_needs_observation_or_initial_fn(self, device: torch.device) -> None:
        task = _toy_task()
        model = _fitted_model(device, task)
        env = ModelEnv(model, task, action_low=-1.0, action_high=1.0)
        with pytest.raises(ValueError, match="initial_obs_fn"):
            env.reset()
        env = ModelEnv(
            model,
            task,
            action_low=[-1.0],
            action_high=[1.0],
            seed=0,
            initial_obs_fn=lambda shape: torch.zeros(*shape, 2, device=device),
        )
        td = env.reset()
        assert td["observation"].shape == (2,) and td["member"].shape == ()
        check_env_specs(env, seed=None)
        assert isinstance(env.action_spec, Bounded)
        assert torch.equal(env.action_spec.space.high.cpu(), torch.ones(1))

    def test_bad_arguments_raise(self, device: torch.device) -> None:
        task = _toy_task()
        model = _fitted_model(device, task)
        with pytest.raises(ValueError, match="propagation"):
            ModelEnv(model, task, action_low=-1.0, action_high=1.0, propagation="ts2")
        with pytest.raises(ValueError, match="does not match"):
            ModelEnv(model, Task("x", 3, 1, task.reward_fn), action_low=-1.0, action_high=1.0)
        with pytest.raises(ValueError, match="action_low must be < action_high"):
            ModelEnv(model, task, action_low=1.0, action_high=-1.0)
