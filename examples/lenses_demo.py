"""The three lenses separate what one number cannot: two demonstrations with their numbers.

The reference text judges a world model through three lenses (predictive fidelity,
uncertainty quality, decision usefulness) and warns that they can disagree. This script
builds the two disagreements it names and measures them with the library's lens functions
(:mod:`torchrl_mbrl.diagnostics.lenses`, the keys every run logs):

(a) **A biased model that is accurate on the data but exploited by the optimiser.** The
    scalar system of ``examples/model_bias_toy.py``, ``s' = 0.9 s + 0.5 a + eps`` with
    ``eps ~ N(0, 0.05**2)``, and two Gaussian models with the true noise: the exact one and
    the toy's biased one, whose action gain is 0.6 instead of 0.5. Fidelity and uncertainty
    are scored on fresh transitions of the behaviour data (``s ~ N(0, 1)``, small exploratory
    actions ``a ~ N(0, 0.2**2)``), where a 20 % gain error is small next to the noise. The
    decision rule is a CEM planner that, from 32 start states, chooses 20-step open-loop
    action sequences in ``[-3, 3]`` maximising the model's expected return
    ``sum_t -(s[t+1] - 2)**2 - 0.1 a[t]**2`` (drive the state to 2). ``predicted_return`` is
    the model's return of the chosen plans, ``realised_return`` the true system's under the
    same plans (both means over starts and 256 noise draws), ``exploitation_gap`` their
    difference. The plans use actions about four times the data's (rms ~0.7-0.8 vs 0.2);
    along them the biased model's one-step error is over three times its error on the data,
    and the plans it prefers are those whose promised return rests on that error. Expected:
    similar ``fidelity/*`` and ``uncertainty/*`` for both models, a gap near 0 for the exact
    model and a large positive one for the biased model.

(b) **An overconfident ensemble.** Two 5-member ensembles on the same 200 transitions of a
    2-D system: a proper one (a bootstrap resample per member, learned log-variance bounds)
    and one whose members all train on the same rows with no log-variance bounds. On fresh
    data shifted partly out of the training region the overconfident ensemble's MSE stays as
    low as the proper one's (lower, as each member uses every row), while its coverage falls
    and its calibration error rises: only the uncertainty lens sees the difference
    (:func:`overconfident_ensemble_demo`). How much better the proper ensemble covers the
    shifted data depends on the seed (clearly at seed 0, barely at 1, not at 2: the
    recorded numbers).

Run it with ``python examples/lenses_demo.py`` (a few seconds for (a); (b) trains two small
ensembles, about a minute on one core). The recorded numbers are in
``examples/benchmarks/results/lenses_demo.md``.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import torch
from torch import Tensor

sys.path.insert(0, str(Path(__file__).resolve().parent))
from model_bias_toy import BIASED_MODEL, NOISE_STD, TRUE_SYSTEM, LinearSystem

from torchrl_mbrl.diagnostics.lenses import (
    decision_metrics,
    fidelity_metrics,
    uncertainty_metrics,
)

__all__ = [
    "TARGET",
    "biased_model_demo",
    "cem_plan",
    "format_table",
    "main",
    "overconfident_ensemble_demo",
    "plan_returns",
]

#: The state the decision task drives to.
TARGET = 2.0
#: Weight of the squared action in the task's cost.
ACTION_COST = 0.1
#: Planning horizon and action bound of the decision task.
HORIZON, ACTION_BOUND = 20, 3.0
#: The behaviour data's action standard deviation (the fidelity lens' distribution).
BEHAVIOUR_ACTION_STD = 0.2
OPEN_LOOP = (1, 5, 10)


def plan_returns(system: LinearSystem, start: Tensor, plans: Tensor, noise: Tensor) -> Tensor:
    """Returns of open-loop plans under ``system`` for each noise draw.

    Args:
        system (LinearSystem): the dynamics (true system or a model's mean).
        start (Tensor): `[S]` start states.
        plans (Tensor): `[S, C, H]` action sequences (``C`` candidates per start).
        noise (Tensor): `[P, H]` process-noise draws (shared by every start and candidate).

    Returns:
        Tensor `[S, C, P]`: ``sum_t -(s[t+1] - TARGET)**2 - ACTION_COST * a[t]**2``.
    """
    s = start[:, None, None].expand(-1, plans.shape[1], noise.shape[0])
    ret = torch.zeros_like(s)
    for t in range(plans.shape[-1]):
        a = plans[..., t : t + 1]
        s = system.A * s + system.B * a + noise[:, t]
        ret = ret - (s - TARGET) ** 2 - ACTION_COST * a**2
    return ret


def cem_plan(
    model: LinearSystem,
    start: Tensor,
    generator: torch.Generator,
    *,
    iterations: int = 10,
    population: int = 300,
    elites: int = 30,
    particles: int = 16,
) -> Tensor:
    """The cross-entropy method's best open-loop plans `[S, H]` under ``model``.

    Each iteration draws ``population`` Gaussian candidates per start (clipped to the
    action bound), scores them by their mean return over ``particles`` noise draws of the
    model's own noise (the same draws for all candidates), and refits mean and std to the
    ``elites`` best.
    """
    num = start.shape[0]
    mean = torch.zeros(num, HORIZON)
    std = torch.full((num, HORIZON), ACTION_BOUND / 2)
    for _ in range(iterations):
        eps = torch.randn(num, population, HORIZON, generator=generator)
        cand = (mean[:, None] + std[:, None] * eps).clamp(-ACTION_BOUND, ACTION_BOUND)
        noise = NOISE_STD * torch.randn(particles, HORIZON, generator=generator)
        score = plan_returns(model, start, cand, noise).mean(-1)  # [S, C]
        top = score.topk(elites, dim=1).indices
        best = torch.gather(cand, 1, top[..., None].expand(-1, -1, HORIZON))
        mean, std = best.mean(1), best.std(1).clamp_min(1e-3)
    return mean


def _one_step(model: LinearSystem, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
    mean = model.A * s + model.B * a
    return mean[:, None], torch.full_like(mean, NOISE_STD**2)[:, None]


def _open_loop_rmse(model: LinearSystem, s: Tensor, a: Tensor, h: int) -> float:
    # from every start t of one behaviour trajectory, the model's mean h steps ahead under the
    # executed actions against the real state
    starts = torch.arange(len(a) - h + 1)
    pred = s[starts]
    for k in range(h):
        pred = model.A * pred + model.B * a[starts + k]
    return float((pred - s[starts + h]).pow(2).mean().sqrt())


def biased_model_demo(seed: int = 0, num_fresh: int = 2000) -> dict[str, dict[str, float]]:
    """Demonstration (a): the lens keys of the exact and the biased model (see the module).

    Args:
        seed (int): seeds the data, the planner and the evaluation draws.
        num_fresh (int): fresh behaviour transitions scored by the fidelity lens.

    Returns:
        ``{"exact": keys, "biased": keys}``: ``fidelity/fresh_*`` (standardised by the
        targets' std, as a model's), ``fidelity/open_loop_rmse_h{1,5,10}`` (env units, along a
        500-step behaviour trajectory), ``uncertainty/coverage_*``, ``calibration_error``,
        ``sharpness`` and the ``decision/*`` keys; plus ``plan_action_rms`` (the plans'
        root-mean-square action) and ``plan_one_step_mse`` (the model's one-step MSE along
        the executed plans, standardised as the fresh one).

    Examples:
        >>> out = biased_model_demo()
        >>> out["biased"]["decision/exploitation_gap"] > 10 * abs(
        ...     out["exact"]["decision/exploitation_gap"])
        True
    """
    g = torch.Generator().manual_seed(seed)
    # fresh behaviour transitions and one behaviour trajectory (the deployment data)
    s = torch.randn(num_fresh, generator=g)
    a = BEHAVIOUR_ACTION_STD * torch.randn(num_fresh, generator=g)
    nxt = TRUE_SYSTEM.step(s, a, NOISE_STD * torch.randn(num_fresh, generator=g))
    scale = torch.atleast_1d((nxt - s).std())  # the model's target scale (delta targets)
    traj_a = BEHAVIOUR_ACTION_STD * torch.randn(500, generator=g)
    traj = [torch.randn((), generator=g)]
    for act in traj_a:
        traj.append(TRUE_SYSTEM.step(traj[-1], act, NOISE_STD * torch.randn((), generator=g)))
    traj_s = torch.stack(traj)
    starts = 0.5 * torch.randn(32, generator=g)
    eval_noise = NOISE_STD * torch.randn(256, HORIZON, generator=g)
    model_noise = NOISE_STD * torch.randn(256, HORIZON, generator=g)

    out: dict[str, dict[str, float]] = {}
    for name, model in (("exact", TRUE_SYSTEM), ("biased", BIASED_MODEL)):
        mean, var = _one_step(model, s, a)
        keys = fidelity_metrics(mean, var, nxt[:, None], scale=scale)
        for h in OPEN_LOOP:
            keys[f"fidelity/open_loop_rmse_h{h}"] = _open_loop_rmse(model, traj_s, traj_a, h)
        unc = uncertainty_metrics(mean, var, nxt[:, None], scale=scale)
        keys.update({k: v for k, v in unc.items() if not math.isnan(v)})
        plans = cem_plan(model, starts, torch.Generator().manual_seed(seed + 1))
        predicted = plan_returns(model, starts, plans[:, None], model_noise).mean()
        realised = plan_returns(TRUE_SYSTEM, starts, plans[:, None], eval_noise).mean()
        keys.update(decision_metrics(float(predicted), float(realised)))
        keys["plan_action_rms"] = float(plans.pow(2).mean().sqrt())
        # the model's one-step error where the plans take the real system
        state, sq = starts, []
        for t in range(HORIZON):
            act = plans[:, t]
            true_next = TRUE_SYSTEM.step(state, act, eval_noise[0, t])
            sq.append(((model.A * state + model.B * act - true_next) / scale).pow(2))
            state = true_next
        keys["plan_one_step_mse"] = float(torch.stack(sq).mean())
        out[name] = keys
    return out


def _ensemble_data(n: int, low: float, high: float, seed: int) -> tuple[Tensor, Tensor, Tensor]:
    # s' = s + 0.1 sin(3 s) + 0.2 a + N(0, 0.02**2), s in [low, high]**2, a in [-1, 1]
    g = torch.Generator().manual_seed(seed)
    obs = low + (high - low) * torch.rand(n, 2, generator=g)
    act = -1.0 + 2.0 * torch.rand(n, 1, generator=g)
    nxt = obs + 0.1 * torch.sin(3 * obs) + 0.2 * act + 0.02 * torch.randn(n, 2, generator=g)
    return obs, act, nxt


#: What makes the second ensemble overconfident: every member trains on the same rows (one
#: "bootstrap", the data itself) and the log-variance head has no bounds (softplus bounds at
#: +-20 that are never pulled in: ``bound_coef=0``).
OVERCONFIDENT = {
    "trainer_kwargs": {"bootstrap": False},
    "ensemble_kwargs": {"init_max_log_var": 20.0, "init_min_log_var": -20.0, "bound_coef": 0.0},
}


def overconfident_ensemble_demo(
    seed: int = 0,
    *,
    num_train: int = 200,
    hidden_sizes: tuple[int, ...] = (64, 64),
    epochs: int = 200,
) -> dict[str, dict[str, float]]:
    """Demonstration (b): a proper ensemble next to an overconfident one.

    Both are :class:`~torchrl_mbrl.models.DynamicsModel` ensembles of 5 members with the same
    architecture, weight decay, seed and ``epochs`` of training (no early stopping) on the
    same ``num_train`` transitions of ``s' = s + 0.1 sin(3 s) + 0.2 a + N(0, 0.02**2)`` with
    ``s`` in ``[-1, 1]**2``. The proper one is the PETS recipe (a bootstrap resample per
    member, learned log-variance bounds with their penalty); the overconfident one trains
    every member on the same rows and has no log-variance bounds (:data:`OVERCONFIDENT`).
    Both are scored by :func:`~torchrl_mbrl.diagnostics.lenses.model_lens_metrics` on 2000 fresh
    transitions from the training region and 2000 from a shifted one, ``s`` in
    ``[0.5, 1.2]**2`` (partly outside the data). ``off_support_fraction`` is the share of
    fresh rows whose ensemble disagreement exceeds the 95th percentile of the disagreement
    at the training rows (:func:`~torchrl_mbrl.diagnostics.lenses.off_support_fraction`).

    Expected: the overconfident ensemble's mean is as good or better (its members use all
    rows), so ``fidelity/fresh_mse`` does not flag it; its ``uncertainty/coverage_*`` fall
    on the shifted data and its calibration error rises. Whether they fall below the proper
    ensemble's depends on the seed (clearly at 0, barely at 1, not at 2).

    Returns:
        ``{"proper / in", "proper / shifted", "overconfident / in",
        "overconfident / shifted"}`` -> lens keys.
    """
    from torchrl_mbrl.diagnostics.lenses import (
        model_lens_metrics,
        model_spread,
        off_support_fraction,
    )
    from torchrl_mbrl.models import DynamicsModel

    train = _ensemble_data(num_train, -1.0, 1.0, seed)
    fresh = {
        "in": _ensemble_data(2000, -1.0, 1.0, seed + 1),
        "shifted": _ensemble_data(2000, 0.5, 1.2, seed + 2),
    }
    out: dict[str, dict[str, float]] = {}
    for name, options in (("proper", {}), ("overconfident", OVERCONFIDENT)):
        trainer = {"max_epochs": epochs, "patience": 10**9, "batch_size": 32}
        trainer.update(options.get("trainer_kwargs", {}))
        model = DynamicsModel(
            2, 1, num_members=5, num_elites=5, hidden_sizes=hidden_sizes, seed=seed,
            trainer_kwargs=trainer, ensemble_kwargs=options.get("ensemble_kwargs"),
        )  # fmt: skip
        model.fit(*train)
        reference = model_spread(model, train[0], train[1])
        for where, (obs, act, nxt) in fresh.items():
            keys = model_lens_metrics(model, obs, act, nxt)
            keys["off_support_fraction"] = off_support_fraction(
                model_spread(model, obs, act), reference
            )
            out[f"{name} / {where}"] = keys
    return out


def format_table(results: dict[str, dict[str, float]], title: str) -> str:
    """A Markdown table: one row per key, one column per model."""
    names = list(results)
    keys = [k for k in results[names[0]] if all(k in results[n] for n in names)]
    lines = [f"**{title}**", "", "| key | " + " | ".join(names) + " |",
             "|---|" + "---:|" * len(names)]
    for k in keys:
        lines.append(f"| `{k}` | " + " | ".join(f"{results[n][k]:.4g}" for n in names) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run the demonstrations and print their tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--only", choices=("a", "b"), default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    if args.only in (None, "a"):
        print(format_table(biased_model_demo(args.seed), "(a) exact vs biased model"))
        print()
    if args.only in (None, "b"):
        print(format_table(overconfident_ensemble_demo(args.seed),
                           "(b) proper vs overconfident ensemble"))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
