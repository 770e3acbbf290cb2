"""Model bias in a 1-D linear system: compounding rollout error and fixed-controller branch scores.

This example reproduces the two worked toys of the reference text's MBPO section ("Worked
example: fixed-controller branch evaluation under model bias" and "Coherent fixed-controller
branch evaluation"). Both use the scalar linear system

    s[t+1] = A * s[t] + B * a[t] + eps[t],      eps[t] ~ N(0, 0.05**2),

with the true parameters ``A = 0.9, B = 0.5`` and a learned model that got the drift right but
over-estimates the action gain: ``A_hat = 0.9, B_hat = 0.6``.

Experiment (a): open-loop multi-step error with common random numbers.
    200 trials start from ``s[0] ~ N(0, 1)`` and apply i.i.d. ``N(0, 1)`` actions for 12 steps.
    The true system, the biased model and an exact copy of the true model all receive the *same*
    initial states, actions and process-noise draws (common random numbers). The exact copy then
    has zero error, so everything the biased model shows is caused by the gain bias alone, not by
    sampling differences. Subtracting the two recursions, the error ``e = s_hat - s`` obeys

        e[t+1] = A * e[t] + (B_hat - B) * a[t],   e[0] = 0,

    a stable recurrence driven by the random actions: the error compounds over the first steps
    but its population variance ``0.1**2 * sum_{i<t} 0.81**i`` saturates at
    ``0.01 / (1 - 0.81)`` (RMSE about 0.229). The sampled RMSE need not grow at every step.
    Stability decides this: with ``|A| > 1`` the same bias would blow up with horizon.

Experiment (b): coherent fixed-controller branch evaluation.
    No policy is learned; this is a deliberately narrow stand-in for MBPO's short model branches.
    A grid of proportional controllers ``a = -K * s`` (``K`` in 0, 0.05, ..., 2) is scored on
    4096 branches that start from a shared bank of states and run *coherently* for k = 1..12
    consecutive steps (each branch advances from its own previous model state; no resets to real
    states). The score after k steps is minus the mean cumulative cost
    ``sum_t s[t+1]**2 + 0.05 * a[t]**2``. The true and biased simulators and every candidate gain
    see the same starts and noise draws, so the comparison does not depend on evaluation order
    and the model-versus-truth score difference carries little Monte Carlo noise.
    Because the model believes actions are 20 % more effective than they are, it prefers a
    smaller gain (model-best K = 1.35 vs true-best K = 1.55 for k >= 3), and the RMSE between
    model and true scores grows with the branch length before levelling as the closed loop
    contracts. Longer coherent branches expose controller scores to more of the model's bias;
    the example does not show that a short branch always selects a better controller.

Both experiments draw their randomness from ``numpy.random.default_rng`` with the seeds the
reference states (0 and 43), in the same draw order, so they print the reference's numbers:
final-step RMSE 0.2226; k = 1: true-best K = 1.50, model-best K = 1.30, score RMSE 0.0516;
k = 3: 1.55 / 1.35 / 0.0915; k = 12: 1.55 / 1.35 / 0.1234.

Run it with ``python examples/model_bias_toy.py`` (well under a second).
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import numpy as np

__all__ = [
    "BIASED_MODEL",
    "TRUE_SYSTEM",
    "BranchEvaluation",
    "LinearSystem",
    "RolloutError",
    "branch_evaluation",
    "cumulative_branch_scores",
    "main",
    "multistep_rmse",
    "population_rmse",
]

#: Process-noise standard deviation shared by both experiments.
NOISE_STD = 0.05
#: Weight of the action penalty in the branch cost ``s**2 + ACTION_COST * a**2``.
ACTION_COST = 0.05


@dataclass(frozen=True)
class LinearSystem:
    """Scalar linear dynamics ``s' = A * s + B * a + eps``.

    Args:
        A (float): state coefficient (drift).
        B (float): action gain.

    Examples:
        >>> LinearSystem(0.9, 0.5).step(np.array([1.0]), np.array([2.0]), np.array([0.0]))
        array([1.9])
    """

    A: float
    B: float

    def step(self, state: np.ndarray, action: np.ndarray, noise: np.ndarray) -> np.ndarray:
        """Advance every row one step with the given (shared) noise draw; shapes broadcast."""
        return self.A * state + self.B * action + noise


TRUE_SYSTEM = LinearSystem(A=0.9, B=0.5)
#: The learned model: drift exact, action gain over-estimated by 0.1.
BIASED_MODEL = LinearSystem(A=0.9, B=0.6)


# --------------------------------------------------------------------------------------------
# Experiment (a): open-loop multi-step RMSE under common random numbers
# --------------------------------------------------------------------------------------------


@dataclass
class RolloutError:
    """Per-step open-loop error of the biased and exact models against the true system.

    Attributes:
        biased_rmse (np.ndarray): `[horizon]`, RMSE over trials after steps 1..horizon.
        exact_rmse (np.ndarray): `[horizon]`, same for an exact copy of the true model (zero
            under common random numbers).
        population_rmse (np.ndarray): `[horizon]`, the analytic RMSE of the biased model for
            i.i.d. `N(0, 1)` actions (what `biased_rmse` estimates).
        gain_bias (float): `B_hat - B_true`.
    """

    biased_rmse: np.ndarray
    exact_rmse: np.ndarray
    population_rmse: np.ndarray
    gain_bias: float

    @property
    def final_rmse(self) -> float:
        """Biased-model RMSE after the last step."""
        return float(self.biased_rmse[-1])


def population_rmse(
    true_system: LinearSystem, model: LinearSystem, horizon: int, action_std: float = 1.0
) -> np.ndarray:
    """Analytic open-loop RMSE of ``model`` when the models differ only in their action gain.

    With a shared drift ``A`` the error obeys ``e[t+1] = A e[t] + (B_hat - B) a[t]``, so for
    i.i.d. actions of std ``action_std`` its variance after ``t`` steps is
    ``((B_hat - B) * action_std)**2 * sum_{i<t} A**(2i)``.

    Args:
        true_system (LinearSystem): the real dynamics.
        model (LinearSystem): the biased model; must share ``A`` with ``true_system``.
        horizon (int): number of steps.
        action_std (float): standard deviation of the random actions.

    Returns:
        np.ndarray: `[horizon]` RMSE after steps 1..horizon.

    Examples:
        >>> population_rmse(TRUE_SYSTEM, BIASED_MODEL, 2).round(4)
        array([0.1   , 0.1345])
    """
    if model.A != true_system.A:
        raise ValueError(
            "population_rmse assumes the model's drift A equals the true A; "
            f"got {model.A} vs {true_system.A}. Use multistep_rmse for the sampled error."
        )
    decay = true_system.A ** (2 * np.arange(horizon))
    variance = ((model.B - true_system.B) * action_std) ** 2 * np.cumsum(decay)
    return np.sqrt(variance)


def multistep_rmse(
    true_system: LinearSystem = TRUE_SYSTEM,
    model: LinearSystem = BIASED_MODEL,
    *,
    horizon: int = 12,
    num_trials: int = 200,
    seed: int = 0,
) -> RolloutError:
    """Open-loop multi-step RMSE of a model that sees the true system's random numbers.

    Draws, in this order from ``np.random.default_rng(seed)``: initial states `[num_trials]`,
    actions `[num_trials, horizon]` and unit normals `[num_trials, horizon]` scaled by
    ``NOISE_STD`` as process noise. The true system, ``model`` and an exact copy of the true
    system are all rolled out with those same draws.

    Args:
        true_system (LinearSystem): the real dynamics.
        model (LinearSystem): the (biased) model.
        horizon (int): rollout length.
        num_trials (int): number of independent rollouts.
        seed (int): seed of the numpy generator.

    Returns:
        RolloutError: per-step RMSEs (see its attributes).

    Examples:
        >>> err = multistep_rmse()
        >>> round(err.final_rmse, 4), float(err.exact_rmse.max())
        (0.2226, 0.0)
    """
    if horizon < 1 or num_trials < 1:
        raise ValueError(f"need horizon >= 1 and num_trials >= 1, got {horizon}, {num_trials}")
    rng = np.random.default_rng(seed)
    initial_states = rng.normal(size=num_trials)
    actions = rng.normal(size=(num_trials, horizon))
    noise = NOISE_STD * rng.normal(size=(num_trials, horizon))

    # Rows: true system, biased model, exact model. Same draws for all three (CRN).
    systems = (true_system, model, true_system)
    states = np.tile(initial_states, (len(systems), 1))
    sq_error = np.empty((2, horizon))
    for t in range(horizon):
        states = np.stack(
            [sys.step(row, actions[:, t], noise[:, t]) for sys, row in zip(systems, states)]
        )
        sq_error[:, t] = np.mean((states[1:] - states[0]) ** 2, axis=1)
    rmse = np.sqrt(sq_error)
    if model.A == true_system.A:
        analytic = population_rmse(true_system, model, horizon)
    else:
        analytic = np.full(horizon, np.nan)
    return RolloutError(
        biased_rmse=rmse[0],
        exact_rmse=rmse[1],
        population_rmse=analytic,
        gain_bias=model.B - true_system.B,
    )


# --------------------------------------------------------------------------------------------
# Experiment (b): coherent fixed-controller branch evaluation
# --------------------------------------------------------------------------------------------


def cumulative_branch_scores(
    system: LinearSystem,
    gains: np.ndarray,
    branch_starts: np.ndarray,
    branch_noise: np.ndarray,
    action_cost: float = ACTION_COST,
) -> np.ndarray:
    """Score proportional controllers ``a = -K s`` on coherent branches of every length.

    Every gain is rolled out from the same starts with the same noise (common random numbers);
    all gains run at once as a `[G, N]` state array. Each branch advances from its own previous
    state for ``k`` consecutive steps; the score of length ``k`` is minus the mean over branches
    of ``sum_{t<k} s[t+1]**2 + action_cost * a[t]**2``.

    Args:
        system (LinearSystem): simulator (true or model).
        gains (np.ndarray): `[G]` feedback gains.
        branch_starts (np.ndarray): `[N]` start states.
        branch_noise (np.ndarray): `[max_branch, N]` process noise, one row per step.
        action_cost (float): weight of the squared action in the stage cost.

    Returns:
        np.ndarray: `[max_branch, G]`, entry ``[k - 1, j]`` is the score of ``gains[j]`` on
        branches of length ``k``.

    Examples:
        >>> gains, starts, noise = np.array([0.0, 1.8]), np.ones(1), np.zeros((1, 1))
        >>> cumulative_branch_scores(TRUE_SYSTEM, gains, starts, noise)
        array([[-0.81 , -0.162]])
    """
    gains = np.asarray(gains, dtype=float)
    if gains.ndim != 1 or branch_starts.ndim != 1 or branch_noise.ndim != 2:
        raise ValueError(
            "expected gains [G], branch_starts [N], branch_noise [max_branch, N]; got shapes "
            f"{gains.shape}, {branch_starts.shape}, {branch_noise.shape}"
        )
    if branch_noise.shape[1] != branch_starts.shape[0]:
        raise ValueError(
            f"branch_noise has {branch_noise.shape[1]} columns but there are "
            f"{branch_starts.shape[0]} branch starts; they must match"
        )
    state = np.broadcast_to(branch_starts, (gains.size, branch_starts.size))
    cumulative_cost = np.zeros_like(state)
    scores = np.empty((branch_noise.shape[0], gains.size))
    for t, noise in enumerate(branch_noise):
        action = -gains[:, None] * state
        state = system.step(state, action, noise)
        cumulative_cost = cumulative_cost + state**2 + action_cost * action**2
        scores[t] = -cumulative_cost.mean(axis=1)
    return scores


@dataclass
class BranchEvaluation:
    """Fixed-controller scores under the true system and the biased model.

    Attributes:
        gains (np.ndarray): `[G]` candidate gains.
        true_scores (np.ndarray): `[max_branch, G]` scores under the true system.
        model_scores (np.ndarray): `[max_branch, G]` scores under the model.
    """

    gains: np.ndarray
    true_scores: np.ndarray
    model_scores: np.ndarray

    @property
    def branch_lengths(self) -> np.ndarray:
        """`[max_branch]` branch lengths 1..max_branch."""
        return np.arange(1, self.true_scores.shape[0] + 1)

    @property
    def true_best_gain(self) -> np.ndarray:
        """`[max_branch]` gain with the best true score for each branch length."""
        return self.gains[np.argmax(self.true_scores, axis=1)]

    @property
    def model_best_gain(self) -> np.ndarray:
        """`[max_branch]` gain the model would pick for each branch length."""
        return self.gains[np.argmax(self.model_scores, axis=1)]

    @property
    def score_rmse(self) -> np.ndarray:
        """`[max_branch]` RMSE over gains between model and true scores."""
        return np.sqrt(np.mean((self.model_scores - self.true_scores) ** 2, axis=1))

    @property
    def true_regret(self) -> np.ndarray:
        """`[max_branch]` true score lost by acting on the model's choice instead of the best."""
        rows = np.arange(self.true_scores.shape[0])
        picked = self.true_scores[rows, np.argmax(self.model_scores, axis=1)]
        return self.true_scores.max(axis=1) - picked


def branch_evaluation(
    true_system: LinearSystem = TRUE_SYSTEM,
    model: LinearSystem = BIASED_MODEL,
    *,
    gains: np.ndarray | None = None,
    num_branches: int = 4096,
    max_branch: int = 12,
    seed: int = 43,
) -> BranchEvaluation:
    """Score a grid of proportional controllers on coherent branches in both simulators.

    Draws, in this order from ``np.random.default_rng(seed)``: branch starts `[num_branches]`
    and unit normals `[max_branch, num_branches]` scaled by ``NOISE_STD`` as process noise.

    Args:
        true_system (LinearSystem): the real dynamics.
        model (LinearSystem): the biased model.
        gains (np.ndarray | None): `[G]` candidate gains; default ``0, 0.05, ..., 2.0``.
        num_branches (int): number of branch starts.
        max_branch (int): longest branch length.
        seed (int): seed of the numpy generator.

    Returns:
        BranchEvaluation: scores and derived best gains / score RMSE per branch length.

    Examples:
        >>> ev = branch_evaluation()
        >>> float(ev.true_best_gain[-1]), float(ev.model_best_gain[-1])
        (1.55, 1.35)
    """
    if num_branches < 1 or max_branch < 1:
        raise ValueError(f"need num_branches, max_branch >= 1, got {num_branches}, {max_branch}")
    if gains is None:
        gains = np.linspace(0.0, 2.0, 41)
    rng = np.random.default_rng(seed)
    branch_starts = rng.normal(size=num_branches)
    branch_noise = NOISE_STD * rng.normal(size=(max_branch, num_branches))
    return BranchEvaluation(
        gains=np.asarray(gains, dtype=float),
        true_scores=cumulative_branch_scores(true_system, gains, branch_starts, branch_noise),
        model_scores=cumulative_branch_scores(model, gains, branch_starts, branch_noise),
    )


# --------------------------------------------------------------------------------------------
# Printing
# --------------------------------------------------------------------------------------------


def format_rollout_table(err: RolloutError) -> str:
    """Table of experiment (a): per-step RMSE of the biased and exact models."""
    lines = [
        "(a) Open-loop RMSE vs truth, common random numbers "
        f"(action-gain bias B_hat - B_true = {err.gain_bias:.2f})",
        f"{'step':>4}  {'biased RMSE':>11}  {'exact RMSE':>10}  {'population RMSE':>15}",
    ]
    for t, (biased, exact, pop) in enumerate(
        zip(err.biased_rmse, err.exact_rmse, err.population_rmse), start=1
    ):
        lines.append(f"{t:>4}  {biased:>11.4f}  {exact:>10.4f}  {pop:>15.4f}")
    lines.append(f"Final-step RMSE ({err.biased_rmse.size} steps): {err.final_rmse:.4f}")
    return "\n".join(lines)


def format_branch_table(ev: BranchEvaluation) -> str:
    """Table of experiment (b): best gains and score RMSE per branch length."""
    lines = [
        "(b) Fixed controllers a = -K s on coherent branches, true system vs biased model",
        f"{'k':>3}  {'true-best K':>11}  {'model-best K':>12}  {'score RMSE':>10}  "
        f"{'true regret':>11}",
    ]
    for k, true_k, model_k, rmse, regret in zip(
        ev.branch_lengths, ev.true_best_gain, ev.model_best_gain, ev.score_rmse, ev.true_regret
    ):
        lines.append(f"{k:>3}  {true_k:>11.2f}  {model_k:>12.2f}  {rmse:>10.4f}  {regret:>11.4f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Run both experiments and print their tables."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rmse-seed", type=int, default=0, help="seed of experiment (a)")
    parser.add_argument("--branch-seed", type=int, default=43, help="seed of experiment (b)")
    args = parser.parse_args(argv)
    print(format_rollout_table(multistep_rmse(seed=args.rmse_seed)))
    print()
    print(format_branch_table(branch_evaluation(seed=args.branch_seed)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
