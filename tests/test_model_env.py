"""ModelEnv: a torchrl ModelBasedEnvBase over a DynamicsModel (rollouts, members, termination)."""

from __future__ import annotations

import torch
from tensordict import TensorDict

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
        2, 1, task=task, num_members=4, num_elites=3, hidden_sizes=(32, 32), device=device,
        seed=seed, trainer_kwargs={"max_epochs": 30},
    )
    model.fit(obs, act, next_obs)
    return model


class TestModelEnv:
    def test_rollout_batch_tsinf_keeps_member(self, device: torch.device) -> None:
        task = _toy_task()
        env = ModelEnv(
            _fitted_model(device, task), task, action_low=-1.0, action_high=1.0, seed=0
        )
        td = env.reset(TensorDict({"observation": torch.zeros(3, 8, 2)}, [3, 8], device=device))
        assert td["member"].shape == (3, 8)
        roll = env.rollout(5, auto_reset=False, tensordict=td, break_when_any_done=False)
        assert roll["next", "reward"].shape == (3, 8, 5, 1)
        assert roll["next", "observation"].shape == (3, 8, 5, 2)
        members = roll["next", "member"]
        assert (members == members[..., :1]).all()
        assert set(members.unique().tolist()) <= set(env.dynamics_model.elite_indices.tolist())
