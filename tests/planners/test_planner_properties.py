"""Property tests for PETSPlanner's outputs: finite, inside the bounds, for any batch shape.

Hypothesis draws the action bounds, the observation batch shape and values, the optimiser
and the propagation; the planner runs over a small (unfitted) ModelEnv, both on its fast
path and through a TransformedEnv.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs import StepCounter, TransformedEnv

from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl.envs import ModelEnv, Task
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner


def _task() -> Task:
    def reward(obs, action, next_obs):
        return -(next_obs**2).sum(-1) - 0.01 * (action**2).sum(-1)

    return Task("toy-2d", 3, 2, reward)


_MODEL = DynamicsModel(3, 2, task=_task(), num_members=3, num_elites=2, hidden_sizes=(8,),
                       seed=0)

bounds = st.lists(
    st.tuples(st.floats(-5.0, 4.5), st.floats(0.01, 5.0)), min_size=2, max_size=2
).map(lambda pairs: (torch.tensor([lo for lo, _ in pairs]),
                     torch.tensor([lo + width for lo, width in pairs])))
batch_shapes = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    bounds=bounds,
    batch_shape=batch_shapes,
    scale=st.floats(0.0, 50.0),
    optimizer=st.sampled_from(["cem", "icem"]),
    propagation=st.sampled_from(["tsinf", "ts1", "expectation"]),
    transformed=st.booleans(),
    obs_dtype=st.sampled_from([torch.float32, torch.float64]),
    seed=st.integers(0, 2**16),
)
def test_actions_finite_in_bounds_any_batch(
    bounds, batch_shape, scale, optimizer, propagation, transformed, obs_dtype, seed
) -> None:
    low, high = bounds
    env = ModelEnv(_MODEL, _task(), action_low=low, action_high=high, propagation=propagation,
                   seed=seed)
    if transformed:
        env = TransformedEnv(env, StepCounter())
    planner = PETSPlanner(env, planning_horizon=3, optim_steps=2, num_candidates=10, top_k=3,
                          num_particles=2, propagation=propagation, optimizer=optimizer,
                          seed=seed)
    g = torch.Generator().manual_seed(seed)
    obs = (scale * torch.randn(*batch_shape, 3, generator=g)).to(obs_dtype)
    for _ in range(2):  # the second call is warm-started
        action = planner(TensorDict({"observation": obs}, batch_shape))["action"]
        assert action.shape == (*batch_shape, 2)
        assert action.dtype == torch.float32
        assert torch.isfinite(action).all()
        assert (action >= low).all() and (action <= high).all()


@settings(max_examples=10, deadline=None)
@given(batch_shape=batch_shapes, bad=st.sampled_from([float("nan"), float("inf")]))
def test_non_finite_observation_is_refused(batch_shape, bad) -> None:
    env = ModelEnv(_MODEL, _task(), action_low=-1.0, action_high=1.0, seed=0)
    planner = PETSPlanner(env, planning_horizon=2, optim_steps=1, num_candidates=4, top_k=2,
                          num_particles=1, seed=0)
    obs = torch.zeros(*batch_shape, 3)
    obs.view(-1, 3)[-1, 0] = bad
    with pytest.raises(NonFiniteError, match="non-finite observation"):
        planner(TensorDict({"observation": obs}, batch_shape))
