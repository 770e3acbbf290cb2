"""torchrl_mbrl.models.branches: the one batched branch rollout, against hand-worked cases."""

from __future__ import annotations

import torch


class _LinearModel:
    """next = obs + action (reward = obs[:, 0]); rows with obs[:, 0] == bad are NaN."""

    def __init__(self, bad: float | None = None) -> None:
        self.bad = bad
        self.calls: list[int] = []

    def sample(self, obs, action, member=None, *, propagation="ts1", generator=None,
               allow_nonfinite=False):
        self.calls.append(obs.shape[0])
        nxt = obs + action
        if self.bad is not None:
            nxt[obs[:, 0] == self.bad] = float("nan")
        return nxt, obs[:, 0].clone(), torch.zeros(obs.shape[0], dtype=torch.long)


class TestBranches:
    """torchrl_mbrl.models.branches.rollout_branches against hand-worked cases."""

    @staticmethod
    def _rollout(model: _LinearModel, start: torch.Tensor, length: int, **kw):
        from torchrl_mbrl.models.branches import rollout_branches

        return list(rollout_branches(
            start, length, policy=lambda obs: torch.ones(obs.shape[0], 1),
            model=model, to_env_action=lambda a: 2 * a,
            termination=lambda obs, action, nxt: nxt[:, 0] >= 4.0, **kw,
        ))  # fmt: skip

    def test_drop_ended_keeps_running_rows_only(self) -> None:
        # starts 0, 1, 3 step by +2: row 3 terminates at once (5 >= 4), row 1 after its
        # second step (1 -> 3 -> 5), row 0 after its second (0 -> 2 -> 4)
        model = _LinearModel()
        steps = self._rollout(model, torch.tensor([[0.0], [1.0], [3.0]]), 5)
        assert len(steps) == 2 and model.calls == [3, 2]
        first, second = steps[0].step, steps[1].step
        assert first.next_obs[:, 0].tolist() == [2.0, 3.0, 5.0]
        assert first.done.tolist() == [False, False, True]
        assert first.action.tolist() == [[1.0]] * 3 and first.env_action.tolist() == [[2.0]] * 3
        assert second.obs[:, 0].tolist() == [2.0, 3.0] and second.done.all()
        assert second.reward.tolist() == [2.0, 3.0]

    def test_non_finite_and_refused_rows_end_their_branch(self) -> None:
        model = _LinearModel(bad=1.0)
        steps = self._rollout(
            model, torch.tensor([[0.0], [1.0], [-8.0]]), 3,
            accept=lambda state, action: state[:, 0] > -5.0,
        )  # fmt: skip
        assert (steps[0].num_nonfinite, steps[0].num_rejected) == (1, 1)
        assert steps[0].step.obs[:, 0].tolist() == [0.0]  # the only row kept
        assert torch.isfinite(steps[0].step.next_obs).all()
        assert model.calls == [3, 1]

    def test_masked_rows_stay_in_place(self) -> None:
        model = _LinearModel()
        steps = self._rollout(model, torch.tensor([[0.0], [3.0]]), 4, drop_ended=False)
        # every row is stepped until none is alive; row 1 ends at step 0, row 0 at step 1
        assert model.calls == [2, 2] and len(steps) == 2
        assert [s.alive.tolist() for s in steps] == [[True, True], [True, False]]
        returns = sum(torch.where(s.alive, s.step.reward, 0.0) for s in steps)
        assert returns.tolist() == [0.0 + 2.0, 3.0]
