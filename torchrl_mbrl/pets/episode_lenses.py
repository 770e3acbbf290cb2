"""The three lenses of one planned PETS episode: the ``fidelity/*``, ``uncertainty/*`` and
``decision/*`` keys of its row, built by the one lens orchestration
(:func:`torchrl_mbrl.diagnostics.lenses.lens_row`) from the probes of
:mod:`torchrl_mbrl.diagnostics.probes`.

Everything here draws from the lenses' own generator, never from the run's streams, so a run
is the same with or without its lenses.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from torchrl_mbrl.diagnostics.lenses import DecisionEvidence, lens_row
from torchrl_mbrl.diagnostics.probes import fresh_prediction, model_spread, open_loop_metrics
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner, PlanEvaluation

__all__ = ["episode_lenses", "evaluate_plans", "planned_inputs"]


def planned_inputs(evaluation: PlanEvaluation) -> tuple[torch.Tensor, torch.Tensor]:
    """The chosen plans' imagined model inputs: particle states ``t = 1 .. H-1`` with the
    plan's action there, live particles only (``([M, o], [M, a])`` on the CPU)."""
    states = evaluation.states[:, :, 1:-1]  # [B, P, H-1, o]
    b, p, h1 = states.shape[:3]
    actions = evaluation.actions[:, None, 1:].expand(b, p, h1, -1)  # [B, P, H-1, a]
    live = ~evaluation.done[:, :, :-1]  # alive at t = 1 .. H-1
    return states[live].cpu(), actions[live].cpu()


@torch.no_grad()
def evaluate_plans(
    planner: PETSPlanner,
    plans: Sequence[tuple[torch.Tensor, torch.Tensor]],
    generator: torch.Generator,
) -> PlanEvaluation:
    """The chosen plans of ``T`` steps (``(obs [o], plan [1, H, A])`` each) rolled out in one
    batch by the planner's particles, drawing from ``generator``."""
    obs = torch.stack([o for o, _ in plans])
    return planner.evaluate_plan(obs, torch.cat([p for _, p in plans]), generator=generator)


def episode_lenses(
    model: DynamicsModel,
    data: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
    *,
    num_fitted: int,
    episode_start: int,
    evaluated: Sequence[PlanEvaluation],
    rewards: Sequence[float],
    planning_horizon: int,
    generator: torch.Generator,
) -> dict[str, float]:
    """The lens keys of the planned episode that just ended, before any refit.

    - fidelity/uncertainty: the current model's
      :func:`~torchrl_mbrl.diagnostics.probes.fresh_prediction` of the transitions stored
      since its last fit (the fresh data);
    - open-loop RMSE along the episode's executed trajectory under its actions (when its
      stored transitions are contiguous, i.e. none was dropped);
    - decision: the predicted first-step rewards summed over the episode vs its return,
      and the share of the chosen plans' imagined states (with the plans' actions there)
      whose epistemic spread (:func:`~torchrl_mbrl.diagnostics.probes.model_spread`,
      ``inf`` where a state or its prediction is not finite) exceeds the 95th percentile of
      the spread on the model's training rows;
    - not a lens key: ``plan_return_predicted`` / ``plan_return_realised`` /
      ``plan_return_gap``, the chosen plans' whole-horizon predicted return vs the real
      return of the ``H`` steps that followed, averaged over the steps with ``H`` steps
      left in the episode (how much the planner over-promised over its horizon).

    Args:
        model (DynamicsModel): the model that planned the episode (not yet refit).
        data (tuple of Tensor): every stored real transition, ``(obs [N, o], action [N, a],
            next_obs [N, o])``.

    Keyword Args:
        num_fitted (int): the first ``num_fitted`` rows of ``data`` are the model's training
            rows, the rest are fresh.
        episode_start (int): the episode's first row in ``data``.
        evaluated (sequence of PlanEvaluation): the episode's chosen plans, rolled out
            (:func:`evaluate_plans`).
        rewards (sequence of float): the episode's stored real rewards, in order.
        planning_horizon (int): ``H``.
        generator (torch.Generator): the lenses' own stream.
    """
    obs, act, nxt = data
    n_fit = num_fitted
    fresh = fresh_prediction(model, obs[n_fit:], act[n_fit:], nxt[n_fit:])
    open_loop = None
    ep_obs, ep_act, ep_nxt = obs[episode_start:], act[episode_start:], nxt[episode_start:]
    if ep_obs.shape[0] > 0 and torch.equal(ep_obs[1:], ep_nxt[:-1]):
        trajectory = torch.cat([ep_obs, ep_nxt[-1:]])
        open_loop = open_loop_metrics(model, trajectory, ep_act, generator=generator)
    query = reference = torch.zeros(0)  # no plans or no fit rows: off-support is nan
    planned = [planned_inputs(e) for e in evaluated]
    if planned and n_fit > 0:
        # a diverged imagined state is off the support by any measure: spread inf
        query = model_spread(model, torch.cat([o for o, _ in planned]),
                             torch.cat([a for _, a in planned]), nonfinite="inf")
        reference = model_spread(model, obs[:n_fit], act[:n_fit], nonfinite="inf")
        reference = reference[torch.isfinite(reference)]
    predicted = sum(float(e.first_reward.sum()) for e in evaluated)
    decision = DecisionEvidence(predicted, float(sum(rewards)), query_spread=query,
                                reference_spread=reference)
    out = lens_row(fresh, open_loop=open_loop, decision=decision)
    h = planning_horizon
    windows = len(rewards) - h + 1
    if evaluated and windows > 0:
        plan_pred = torch.cat([e.predicted_return for e in evaluated])[:windows].double()
        real = torch.as_tensor(rewards, dtype=torch.float64).unfold(0, h, 1).sum(-1)
        out["plan_return_predicted"] = float(plan_pred.mean())
        out["plan_return_realised"] = float(real.mean())
        out["plan_return_gap"] = float((plan_pred - real).mean())
    return out
