"""PETS returns per episode over seeds, and CEM vs iCEM at a fixed share of the model calls.

For every env, optimizer and seed this runs :class:`torchrl_mbrl.pets.PETS` with the env's
preset (``PETSConfig.preset(env_id)``) and records each episode's return, success,
particle-steps through the model per action (the model-call budget), planning time and CPU
time. iCEM gets ``--icem-budget`` of CEM's candidate evaluations per action (its population
is sized so), so "iCEM reaches CEM's returns" is measured at that share of model calls.

Targets from the issue: swing-up success within 10 episodes; Pendulum-v1 mean return
>= -200 over episodes 6-10; InvertedPendulum-v5 return 1000 by episode 5.

Usage::

    python examples/benchmarks/pets_returns.py --envs mbrl/CartPoleSwingUp-v0 --seeds 0 \
        --optimizers cem icem --out examples/benchmarks/results/pets_returns.md
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import sys
from pathlib import Path
from typing import Any

import torch

from torchrl_mbrl.pets import PETS, PETSConfig
from torchrl_mbrl.planners import CEMOptimizer, ICEMOptimizer


def icem_candidates(planner: Any, share: float) -> int:
    """Largest iCEM first population whose evaluations per action are <= share x CEM's."""
    cem = CEMOptimizer(1, planner.planning_horizon, num_candidates=planner.num_candidates,
                       top_k=planner.top_k, optim_steps=planner.optim_steps)
    budget = share * cem.evaluations_per_call()
    best = 2 * planner.top_k
    for n in range(2 * planner.top_k, planner.num_candidates + 1):
        icem = ICEMOptimizer(1, planner.planning_horizon, num_candidates=n,
                             top_k=planner.top_k, optim_steps=planner.optim_steps)
        if icem.evaluations_per_call() <= budget:
            best = n
    return best


def run(env_id: str, optimizer: str, seed: int, args: argparse.Namespace) -> dict[str, Any]:
    config = PETSConfig.preset(env_id).replace(optimizer=optimizer, progress=False)
    if args.episodes:
        config = config.replace(episodes=args.episodes)
    if optimizer == "icem":
        config = config.replace(num_candidates=icem_candidates(config.planner, args.icem_budget))
    out = Path(args.run_dir) / f"{env_id.replace('/', '_')}-{optimizer}-s{seed}"
    agent = PETS(env_id, config, seed=seed, out_dir=out)
    rows = agent.learn().history  # config.episodes planned episodes, after the random phase
    planned = [r for r in rows if not r["random"]]
    return dict(env_id=env_id, optimizer=optimizer, seed=seed, rows=rows,
                num_candidates=config.planner.num_candidates,
                model_rows_per_step=statistics.mean(r["model_rows_per_step"] for r in planned),
                plan_ms=statistics.mean(r["plan_ms"] for r in planned),
                cpu_time_s=rows[-1]["cpu_time_s"], wall_time_s=rows[-1].get("wall_time_s"))


def verdict(env_id: str, rows: list[dict[str, Any]]) -> str:
    if env_id == "mbrl/CartPoleSwingUp-v0":
        hits = [r["episode"] for r in rows if r.get("success")]
        return f"first success at episode {hits[0]}" if hits else "no success"
    if env_id == "Pendulum-v1":
        late = [r["return"] for r in rows if 6 <= r["episode"] <= 10]
        return f"mean return episodes 6-10: {statistics.mean(late):.1f}" if late else "-"
    if env_id == "InvertedPendulum-v5":
        planned = [r for r in rows if not r["random"]]
        hit = [i + 1 for i, r in enumerate(planned) if r["return"] >= 1000]
        best = max(r["return"] for r in planned)
        return (f"1000 at planned episode {hit[0]}" if hit else
                f"best planned return {best:.0f} (no 1000)")
    return "-"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--envs", nargs="+", default=list(PETSConfig.presets)[:3])
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--optimizers", nargs="+", default=["cem", "icem"])
    p.add_argument("--episodes", type=int, default=None,
                   help="planned episodes (default: the preset's)")
    p.add_argument("--icem-budget", type=float, default=1 / 3)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--run-dir", default="runs/bench_pets_returns")
    p.add_argument("--out", default=None, help="append a markdown section here")
    args = p.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    results = []
    for env_id in args.envs:
        for optimizer in args.optimizers:
            for seed in args.seeds:
                res = run(env_id, optimizer, seed, args)
                results.append(res)
                rets = ", ".join(f"{r['return']:.1f}" for r in res["rows"])
                print(f"{env_id} {optimizer} seed {seed}: {rets} | {verdict(env_id, res['rows'])}",
                      flush=True)
    lines = [
        "# PETS returns per episode",
        "",
        f"- command: `{' '.join([os.path.basename(sys.executable), *sys.argv])}`",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- machine: {os.cpu_count()} logical CPUs (AMD EPYC), torch {torch.__version__}, "
        f"{torch.get_num_threads()} torch threads; load average at start "
        f"{load_before[0]:.1f}, at end {os.getloadavg()[0]:.1f} (CPU shared with other jobs: "
        "wall and planning times are inflated; cpu_time_s is this process's own CPU time)",
        f"- seeds: {args.seeds}; iCEM budget share: {args.icem_budget:.2f} of CEM's candidate "
        "evaluations per action",
        "",
        "| env | optimizer | seed | candidates | model rows/action | plan ms/action | "
        "CPU s total | returns per episode (random-action episodes first) | verdict |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for res in results:
        rets = ", ".join(
            f"{r['return']:.1f}" + ("*" if r.get("success") else "") for r in res["rows"]
        )
        lines.append(
            f"| {res['env_id']} | {res['optimizer']} | {res['seed']} | {res['num_candidates']} "
            f"| {res['model_rows_per_step']:.0f} | {res['plan_ms']:.0f} | "
            f"{res['cpu_time_s']:.0f} | {rets} | {verdict(res['env_id'], res['rows'])} |"
        )
    lines += ["", "`*` = the env reported success at the episode's last step.", ""]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a") as f:
            f.write(text)
        with open(Path(args.out).with_suffix(".json"), "a") as f:
            f.write(json.dumps([{k: v for k, v in r.items()} for r in results]) + "\n")


if __name__ == "__main__":
    main()
