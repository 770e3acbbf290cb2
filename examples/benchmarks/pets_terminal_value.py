"""Value-guided PETS (an extension) against baseline PETS, same seeds, as one sweep.

One trial per env x value setting x seed, every trial at the env's PETS preset; the value
settings are ``none`` (baseline PETS: undiscounted returns, no value), ``td`` (a state value
fitted by TD(lambda) on the loop's real transitions) and ``sac`` (a soft actor-critic's
``min_i Q_i(s, mu(s))``), both learned while PETS collects (:mod:`torchrl_mbrl.value`) with
the settings below, and ``sac_branches`` (the SAC value trained mostly on model branches from
real states, MBPO's InvertedPendulum setting: 400 one-step branches per real step, 5 % real
rows per batch). ``--value-set KEY=JSON`` overrides a value setting of every learned value,
``--pets-set KEY=JSON`` a PETS setting of every PETS trial (e.g. ``planning_horizon=5``, on
both sides). ``--sac-baseline`` adds SB3 SAC at the same env steps (MBPO's SAC baseline,
``model_based=False``) for the envs given with ``--sac-steps``.

Targets: InvertedPendulum-v5 return 1000 within 5 planned episodes; swing-up success within
10; Pendulum-v1 mean return >= -200 over planned episodes 6-10.

Usage::

    python examples/benchmarks/pets_terminal_value.py --envs InvertedPendulum-v5 \
        --values none td --seeds 0 1 2 --out runs/bench_pets_terminal_value
"""

from __future__ import annotations

import argparse
import json
import runpy
from pathlib import Path
from typing import Any

from torchrl_mbrl.sweep import Suite, TrialSpec
from torchrl_mbrl.sweep.bench import add_sweep_arguments, run_benchmark

# the same targets as the PETS returns benchmark (one declaration), from any folder
TARGETS = runpy.run_path(str(Path(__file__).with_name("pets_returns.py")))["TARGETS"]
#: the learned values' settings (ValueConfig's defaults; listed so the record names them)
VALUE = dict(value_discount=0.99, value_tau=0.05, value_utd=10, value_hidden_sizes=(64, 64))
#: the model branches of ``sac_branches`` (MBPO's InvertedPendulum preset: 100,000 branches
#: every 250 steps, length 1, real ratio 0.05)
BRANCHES = dict(value_branches=400, value_branch_length=1, value_real_ratio=0.05)
#: each --values setting: its learner (``terminal_value``) and settings beyond VALUE
LEARNED = {"td": ("td", {}), "sac": ("sac", {}), "sac_branches": ("sac", BRANCHES)}


def trials(args: argparse.Namespace) -> list[TrialSpec]:
    out = []
    for env_id in args.envs:
        for seed in args.seeds:  # seed-major: a run cut short has both sides of each seed
            for value in args.values:
                overrides: dict[str, Any] = dict(args.pets_set)
                if value != "none":
                    learner, extra = LEARNED[value]
                    overrides.update(VALUE, terminal_value=learner, **extra, **args.value_set)
                if args.episodes:
                    overrides["episodes"] = args.episodes
                setting = "baseline" if value == "none" else f"value_{value}" + "".join(
                    f"-{k}={v}" for k, v in sorted(args.value_set.items()))
                setting += "".join(f"-{k}={v}" for k, v in sorted(args.pets_set.items()))
                out.append(TrialSpec.make("pets", env_id, seed, overrides, setting,
                                          TARGETS.get(env_id)))
            for env_steps in ([args.sac_steps.get(env_id)] if args.sac_baseline else []):
                if env_steps:
                    # evaluated every --sac-eval-every env steps (an MBPO epoch)
                    every = min(args.sac_eval_every, env_steps)
                    out.append(TrialSpec.make("sac", env_id, seed,
                                              {"steps": env_steps, "epoch_length": every},
                                              f"sac_{env_steps}"))
    return out


def _steps(text: str) -> tuple[str, int]:
    env_id, _, steps = text.rpartition("=")
    return env_id, int(steps)


def _setting(text: str) -> tuple[str, Any]:
    key, _, value = text.partition("=")
    return key, json.loads(value)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=["InvertedPendulum-v5"])
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--values", nargs="+", default=["none", "td"],
                   choices=["none", *LEARNED])
    p.add_argument("--value-set", type=_setting, nargs="*", default=[],
                   help="KEY=JSON overrides of the learned values' settings, e.g. "
                        "value_tau=0.005 value_branch_length=5")
    p.add_argument("--pets-set", type=_setting, nargs="*", default=[],
                   help="KEY=JSON overrides of every PETS trial, baseline included, e.g. "
                        "planning_horizon=5")
    p.add_argument("--episodes", type=int, default=None,
                   help="planned episodes (default: the preset's)")
    p.add_argument("--sac-baseline", action="store_true")
    p.add_argument("--sac-steps", type=_steps, nargs="*", default=[],
                   help="ENV=STEPS: SB3 SAC's env steps per env (e.g. Reacher-v5=500)")
    p.add_argument("--sac-eval-every", type=int, default=50,
                   help="env steps between the SAC baseline's evaluations (its epoch_length; "
                        "default 50, one Reacher episode)")
    add_sweep_arguments(p, "runs/bench_pets_terminal_value")
    args = p.parse_args()
    args.sac_steps = dict(args.sac_steps)
    args.value_set = dict(args.value_set)
    if any(not k.startswith("value_") for k in args.value_set):
        p.error("--value-set takes value_* settings (use --pets-set for the others)")
    args.pets_set = dict(args.pets_set)
    run_benchmark(Suite("pets-terminal-value", "PETS with and without a learned terminal "
                        "value (an extension), same seeds", tuple(trials(args))), args)


if __name__ == "__main__":
    main()
