"""PETSPlanner(terminal_value=, discount=): a value at the horizon, an explicit extension."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_mbrl.planners import PETSPlanner


class LineEnv(EnvBase):
    """x' = x + a on a line, a in [-1, 1]; reward ``reward`` per step; terminated past ``wall``.

    Deterministic, one 'member': every number a planner computes over it is known exactly.
    """

    propagation = "tsinf"

    def __new__(cls, *args: object, **kwargs: object) -> LineEnv:
        # not batch-locked: planners add candidates x particles as batch dims
        return super().__new__(cls, *args, _batch_locked=False, **kwargs)

    def __init__(self, reward: float = 0.0, wall: float = 100.0) -> None:
        super().__init__(batch_size=())
        self.reward_value, self.wall = reward, wall
        self.observation_spec = Composite(observation=Unbounded((1,)))
        self.action_spec = Bounded(-1.0, 1.0, (1,))
        self.reward_spec = Unbounded((1,))
        self.state_spec = Composite(observation=Unbounded((1,)))  # carried through transforms

    @property
    def elite_ids(self) -> torch.Tensor:
        return torch.zeros(1, dtype=torch.long)

    def step_tensors(self, obs, action, member, done=None, *, propagation=None, dtype=None):
        nxt = obs + action.clamp(-1.0, 1.0)
        reward = torch.full(obs.shape[:-1], self.reward_value)
        return nxt, reward, (nxt[..., 0] > self.wall), member

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: object) -> TensorDictBase:
        obs = tensordict.get("observation")
        return TensorDict({"observation": obs.clone()}, batch_size=obs.shape[:-1])

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        obs, action = tensordict.get("observation"), tensordict.get("action")
        nxt, reward, terminated, _ = self.step_tensors(obs, action, None)
        return TensorDict(
            {"observation": nxt, "reward": reward.unsqueeze(-1),
             "terminated": terminated.unsqueeze(-1), "done": terminated.unsqueeze(-1)},
            batch_size=obs.shape[:-1],
        )

    def _set_seed(self, seed: int | None) -> None:
        pass


def planner(env: EnvBase, **kwargs) -> PETSPlanner:
    settings = dict(planning_horizon=3, optim_steps=4, num_candidates=64, top_k=8,
                    num_particles=2, seed=0)
    return PETSPlanner(env, **{**settings, **kwargs})


@pytest.mark.parametrize("transformed", [False, True])
def test_discounted_rewards_and_terminal_value_sum_exactly(transformed: bool) -> None:
    # Hand-worked, H = 3, r = 1, gamma = 0.5, V = 8: 1 + 0.5 + 0.25 + 0.5**3 * 8 = 2.75.
    # A planner ignoring the discount gets 3 + 8 = 11 (rewards only: 4, value only: 9.75),
    # one ignoring the value 1.75, one discounting the value by gamma**(H-1) 3.75.
    env = LineEnv(reward=1.0)
    env = TransformedEnv(env, StepCounter()) if transformed else env
    p = planner(env, terminal_value=lambda s: torch.full(s.shape[:-1], 8.0), discount=0.5)
    returns, _ = p.particle_returns(torch.zeros(1, 1), torch.zeros(1, 1, 3, 1))
    torch.testing.assert_close(returns, torch.full((1, 1, 2), 2.75))
    baseline = planner(LineEnv(reward=1.0))
    returns, _ = baseline.particle_returns(torch.zeros(1, 1), torch.zeros(1, 1, 3, 1))
    torch.testing.assert_close(returns, torch.full((1, 1, 2), 3.0))  # 1 + 1 + 1


def test_terminated_particles_get_no_terminal_value() -> None:
    value = lambda s: 100.0 + s[..., 0]  # noqa: E731
    p = planner(LineEnv(reward=1.0, wall=1.5), terminal_value=value, discount=0.9)
    actions = torch.tensor([[[[1.0], [1.0], [1.0]], [[0.0], [0.0], [0.0]]]])  # [B=1, N=2, H, A]
    returns, _ = p.particle_returns(torch.zeros(1, 1), actions)
    # candidate 0: x = 1, 2 (> wall: terminated at its 2nd step): 1 + 0.9, nothing after;
    # candidate 1: stays at 0: 1 + 0.9 + 0.81 + 0.9**3 * V(0)
    torch.testing.assert_close(returns[0, 0], torch.full((2,), 1.9))
    torch.testing.assert_close(returns[0, 1], torch.full((2,), 2.71 + 0.729 * 100.0))


@pytest.mark.parametrize("optimizer", ["cem", "icem"])
def test_a_value_that_favours_a_region_steers_the_action(optimizer: str) -> None:
    start = TensorDict({"observation": torch.zeros(1)}, [])
    for goal, sign in ((2.0, 1.0), (-2.0, -1.0)):
        p = planner(LineEnv(), optimizer=optimizer,
                    terminal_value=lambda s, g=goal: -(s[..., 0] - g) ** 2)
        action = p(start.clone())["action"]
        assert sign * float(action) > 0.5, (goal, float(action))
        assert p.last_info["terminal_share"] == pytest.approx(1.0)  # rewards are all 0 here
    # without a value every plan scores 0: nothing pulls the action to a side
    flat = planner(LineEnv(), optimizer=optimizer)
    assert abs(float(flat(start.clone())["action"])) < 0.5
    assert "terminal_share" not in flat.last_info


def test_tensordict_module_and_transformed_env_path_agree() -> None:
    fn = lambda s: (3.0 * s[..., 0]).unsqueeze(-1)  # noqa: E731  [N, 1] output
    module = TensorDictModule(fn, in_keys=["observation"], out_keys=["state_value"])
    actions = torch.rand(2, 5, 3, 1) * 2 - 1
    obs = torch.tensor([[0.5], [-1.0]])
    fast = planner(LineEnv(reward=0.5), terminal_value=fn, discount=0.8)
    returns_fast, _ = fast.particle_returns(obs, actions)
    via_td = planner(TransformedEnv(LineEnv(reward=0.5), StepCounter()), terminal_value=module,
                     discount=0.8)
    returns_td, _ = via_td.particle_returns(obs, actions)
    torch.testing.assert_close(returns_fast, returns_td)
    end = obs[:, None, :] + actions.clamp(-1, 1).sum(2)  # [B, N, 1]
    expected = 0.5 * (1 + 0.8 + 0.64) + 0.8**3 * 3.0 * end[..., 0]
    torch.testing.assert_close(returns_fast, expected[..., None].expand(2, 5, 2))


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="discount"):
        planner(LineEnv(), discount=0.0)
    with pytest.raises(TypeError, match="terminal_value"):
        planner(LineEnv(), terminal_value=3.0)
    p = planner(LineEnv(), terminal_value=lambda s: torch.zeros(s.shape[0], 2))
    with pytest.raises(ValueError, match=r"\[N\] or \[N, 1\]"):
        p.particle_returns(torch.zeros(1, 1), torch.zeros(1, 1, 3, 1))
