"""MBPO's cost model: seconds per component at the MBPO authors' Hopper scale, and a projection.

Components, each timed at every ``--threads`` value:

- **update**: one SAC gradient step (batch 256, SAC's [256, 256] nets on Hopper-v5's standard
  observation), SB3's ``SAC.train`` beside MBPO's fused step
  (:class:`sb3_mbrl.sac_update.FusedSACUpdate`) and its eager copy of SB3's step, on the same
  nets, buffer and batch size, interleaved;
- **refit**: the dynamics model (7 x 4 x 200, 5 elites, learned reward) fitted on ``--rows``
  real Hopper rows: cold (fresh model, per-epoch holdout checks, patience 10), warm as MBPO
  refits today (250 new rows, per-epoch checks), and warm with holdout checks every
  ``--eval-every`` optimiser steps; the test NLL (the elite mixture's, env units, on 2,000
  fresh rows) of each beside the cold fit's;
- **branches**: ``--branches`` model branches of the SAC policy, lengths 1 and 15.

Then the projection of a Hopper 100k run at the authors' schedule (5,000 random steps, then 20
updates per env step, a refit and a fresh branch set every 250 steps, branch length 1 -> 15
over epochs 20 -> 150): the sum of the components' measured costs, refits interpolated in
the row count.

Run alone on the machine (it is a timing benchmark), e.g.::

    python examples/benchmarks/mbpo_cost.py --threads 1 2 --rows 5000 25000
    python examples/benchmarks/mbpo_cost.py --component update --threads 1 2
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import torch as th

from torchrl_mbrl._common.hardware import cpu_flags, cpu_model

ENV_ID = "Hopper-v5"
BATCH = 256


def machine() -> dict[str, Any]:
    """``lscpu``'s model name and the flags that decide bf16, plus the load average."""
    return {
        "platform": platform.platform(), "torch": th.__version__, "cpu": cpu_model(),
        "flags": sorted(f for f in cpu_flags() if f.startswith(("avx512", "amx", "avx2"))),
        "loadavg": [round(x, 2) for x in os.getloadavg()], "cores": os.cpu_count(),
    }  # fmt: skip


def hopper_rows(n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` real Hopper-v5 transitions (standard observation) under uniform random actions."""
    env = gym.make(ENV_ID)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows: dict[str, list[np.ndarray]] = {k: [] for k in ("obs", "act", "next", "rew", "done")}
    for _ in range(n):
        act = rng.uniform(-1.0, 1.0, size=3).astype(np.float32)
        nxt, rew, term, trunc, _ = env.step(act)
        for k, v in zip(rows, (obs, act, nxt, rew, term)):
            rows[k].append(np.asarray(v))
        obs = nxt
        if term or trunc:
            obs, _ = env.reset()
    return {k: np.stack(v).astype(np.float32) for k, v in rows.items()}


# --- the SAC update ------------------------------------------------------------------------
def bench_update(device: str, reps: int, steps: int) -> dict[str, float]:
    from stable_baselines3 import SAC

    from sb3_mbrl.sac_update import EagerSACUpdate, FusedSACUpdate

    model = SAC("MlpPolicy", ENV_ID, learning_starts=0, batch_size=BATCH, seed=0, device=device)
    data = hopper_rows(5000, seed=1)
    for i in range(5000):
        model.replay_buffer.add(
            data["obs"][i : i + 1], data["next"][i : i + 1], data["act"][i : i + 1],
            data["rew"][i : i + 1], data["done"][i : i + 1], [{}],
        )  # fmt: skip
    model._setup_learn(1, None)
    sample = lambda: model.replay_buffer.sample(BATCH)  # noqa: E731
    fused, eager = FusedSACUpdate(model), EagerSACUpdate(model)
    runs: dict[str, Any] = {
        "sb3_ms": lambda: model.train(gradient_steps=steps, batch_size=BATCH),
        "fused_ms": lambda: fused.run(sample, steps),
        "eager_ms": lambda: eager.run(sample, steps),
    }
    for fn in runs.values():  # warm-up
        fn()
    times: dict[str, list[float]] = {k: [] for k in runs}
    for _ in range(reps):
        for key, fn in runs.items():
            start = time.perf_counter()
            fn()
            times[key].append((time.perf_counter() - start) / steps * 1e3)
    out = {k: statistics.median(v) for k, v in times.items()}
    out["fused_vs_sb3"] = out["fused_ms"] / out["sb3_ms"]
    return out


# --- refits --------------------------------------------------------------------------------
def _model(device: str, seed: int, **trainer: Any) -> Any:
    from torchrl_mbrl.envs import task_for_observation
    from torchrl_mbrl.models import DynamicsModel

    return DynamicsModel(
        11, 3, num_members=7, num_elites=5, hidden_sizes=(200, 200, 200, 200),
        learn_reward=True, task=task_for_observation(ENV_ID, 11), device=device, seed=seed,
        trainer_kwargs=trainer,
    )  # fmt: skip


def _fit(model: Any, data: dict[str, np.ndarray], n: int) -> float:
    t = {k: th.as_tensor(v[:n]) for k, v in data.items()}
    start = time.perf_counter()
    model.fit(t["obs"], t["act"], t["next"], t["rew"])
    return time.perf_counter() - start


def test_nll(model: Any, test: dict[str, np.ndarray]) -> float:
    """Gaussian NLL (per dim, env units) of the elite mixture's moments on the test rows."""
    obs, act = th.as_tensor(test["obs"]), th.as_tensor(test["act"])
    pred = model.predict(obs.to(model.input_mean.device), act.to(model.input_mean.device))
    mean = th.cat([pred.next_obs_mean, pred.reward_mean.unsqueeze(-1)], -1).cpu()
    var = th.cat([pred.total_var, (pred.reward_aleatoric_var + pred.reward_epistemic_var)
                  .unsqueeze(-1)], -1).cpu().clamp_min(1e-12)  # fmt: skip
    target = th.cat([th.as_tensor(test["next"]), th.as_tensor(test["rew"]).unsqueeze(-1)], -1)
    return float(0.5 * ((target - mean).square() / var + var.log() + math.log(2 * math.pi)).mean())


def bench_refit(device: str, rows: list[int], eval_every: int) -> list[dict[str, float]]:
    top = max(rows) + 250
    data = hopper_rows(top + 2000, seed=2)
    test = {k: v[top:] for k, v in data.items()}
    out = []
    for n in rows:
        cold = _model(device, seed=0)
        row: dict[str, float] = {"rows": n, "cold_s": _fit(cold, data, n)}
        row["cold_epochs"] = cold.last_report.epochs
        row["cold_test_nll"] = test_nll(cold, test)
        state = {k: v.clone() for k, v in cold.state_dict().items()}
        for name, trainer in (("warm", {}), ("warm_k", {"eval_every": eval_every})):
            warm = _model(device, seed=0, **trainer)
            warm.load_state_dict(state)
            row[f"{name}_s"] = _fit(warm, data, n + 250)
            row[f"{name}_steps"] = warm.last_report.grad_steps
            row[f"{name}_test_nll"] = test_nll(warm, test)
        out.append(row)
        print(json.dumps(row), flush=True)
    return out


# --- branches ------------------------------------------------------------------------------
def bench_branches(device: str, branches: int) -> dict[str, float]:
    from sb3_mbrl import MBPO

    agent = MBPO("MlpPolicy", ENV_ID, learning_starts=0, seed=0, device=device,
                 rollout_batch_size=branches, eval_episodes=0)  # fmt: skip
    data = hopper_rows(5000, seed=3)
    t = {k: th.as_tensor(v) for k, v in data.items()}
    agent.dynamics_model.fit(t["obs"], t["act"], t["next"], t["rew"], max_epochs=5)
    start_obs = t["obs"][th.randint(5000, (branches,))].to(agent.device)
    out = {}
    for length in (1, 15):
        gen = th.Generator(device=agent.device).manual_seed(0)
        begin = time.perf_counter()
        with th.no_grad():
            for _ in agent._branches(start_obs, length, gen):
                pass
        out[f"length{length}_s"] = time.perf_counter() - begin
    return out


# --- the projection ------------------------------------------------------------------------
def project(update_ms: float, refits: list[dict[str, float]], key: str,
            branch1_s: float, branch15_s: float) -> dict[str, float]:  # fmt: skip
    """Hours of a Hopper 100k run at the ``Hopper-v5`` preset's schedule (the authors') from
    the measured components."""
    from sb3_mbrl.mbpo.config import MBPOConfig
    from sb3_mbrl.mbpo.schedule import rollout_length

    cfg = MBPOConfig.for_env(ENV_ID)
    steps, random_steps = 100_000, cfg.sac.learning_starts
    xs = [r["rows"] for r in refits]
    ys = [r[key] for r in refits]
    refit_s = branch_s = 0.0
    for at in range(random_steps, steps, cfg.model_train_freq):
        refit_s += float(np.interp(at, xs, ys, left=ys[0] * at / xs[0]))
        length = rollout_length(cfg.rollout_schedule, at // cfg.epoch_length)
        branch_s += branch1_s + (branch15_s - branch1_s) * (length - 1) / 14
    update_h = (steps - random_steps) * cfg.sac.gradient_steps * update_ms / 1e3 / 3600
    return {"update_h": update_h, "refit_h": refit_s / 3600, "branch_h": branch_s / 3600,
            "total_h": update_h + (refit_s + branch_s) / 3600}  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--component", choices=["update", "refit", "branches", "all"],
                        default="all")  # fmt: skip
    parser.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--rows", type=int, nargs="+", default=[5000, 25000, 100000])
    parser.add_argument("--eval-every", type=int, default=250)
    parser.add_argument("--branches", type=int, default=100_000)
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--steps", type=int, default=100, help="SAC updates per timed call")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()
    results: dict[str, Any] = {
        "machine": machine(), "date": time.strftime("%Y-%m-%d"),
        "args": vars(args) | {"json": str(args.json)}, "threads": {},
    }  # fmt: skip
    print(json.dumps(results["machine"]))
    for threads in args.threads:
        th.set_num_threads(threads)
        res: dict[str, Any] = {}
        if args.component in ("update", "all"):
            res["update"] = bench_update(args.device, args.reps, args.steps)
            print(f"threads={threads} update: " + json.dumps(res["update"]), flush=True)
        if args.component in ("branches", "all"):
            res["branches"] = bench_branches(args.device, args.branches)
            print(f"threads={threads} branches: " + json.dumps(res["branches"]), flush=True)
        if args.component in ("refit", "all"):
            res["refit"] = bench_refit(args.device, args.rows, args.eval_every)
        if args.component == "all":
            for upd, key in (("sb3_ms", "warm_s"), ("fused_ms", "warm_k_s")):
                res[f"projection_{upd}_{key}"] = project(
                    res["update"][upd], res["refit"], key,
                    res["branches"]["length1_s"], res["branches"]["length15_s"],
                )  # fmt: skip
                print(f"threads={threads} projection ({upd}, {key}): "
                      + json.dumps(res[f"projection_{upd}_{key}"]), flush=True)  # fmt: skip
        results["threads"][str(threads)] = res
    results["machine"]["loadavg_end"] = [round(x, 2) for x in os.getloadavg()]
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
