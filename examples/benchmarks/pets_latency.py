"""PETS planning latency per action at the reference setting, against the machine's matmul rate.

Reference setting (PETS paper): 350 candidates, 35 elites, horizon 15, 5 CEM iterations,
20 particles per candidate, an ensemble of 7 members x 4 hidden layers x 200 units (5
elites). One action then pushes ``350 * 20 * 15 * 5 = 525,000`` particle-steps through the
network. The script times :class:`torchrl_mbrl.planners.PETSPlanner` in several variants
(fp32; bf16 autocast; ``torch.compile`` of the ensemble forward) and, on the same
``ModelEnv``, torchrl's own ``CEMPlanner`` (one rollout per candidate, no particles: 20x
fewer rows), and reports

- wall seconds per action (median of ``--repeats``) and process CPU seconds per action
  (all threads; on a shared machine wall time also counts other jobs' time slices);
- achieved GFLOP/s of the network matmuls (counted analytically) next to the dense-matmul
  rate measured in the same run at the same shapes and at a large square shape.

Usage::

    python examples/benchmarks/pets_latency.py --threads 2 --repeats 3 \
        --out examples/benchmarks/results/pets_latency.md

Old versus new code, side by side in one run (``--compare``): each round starts one worker
process per source tree (``PYTHONPATH=<tree>``, this file's ``--worker`` mode, which uses
only API both trees share) and alternates them, so both see the same machine load::

    git worktree add /tmp/lat_base <old commit>
    python examples/benchmarks/pets_latency.py --compare /tmp/lat_base . --rounds 4 \
        --threads 1 --variants fp32,bf16
"""

from __future__ import annotations

import argparse
import datetime
import itertools
import json
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Callable

import torch
from tensordict import TensorDict
from torchrl.modules.planners import CEMPlanner

from torchrl_mbrl._common.hardware import cpu_model, describe_flags
from torchrl_mbrl.envs import get_task
from torchrl_mbrl.envs.model_env import ModelEnv
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.planners import PETSPlanner, PlannerConfig

# The PETS paper's reference setting, as PlannerConfig declares it.
REF = {k: v for k, v in PlannerConfig().planner_kwargs().items() if k in (
    "planning_horizon", "optim_steps", "num_candidates", "top_k", "num_particles")}


GEMM_OPS = ("aten::mm", "aten::addmm", "aten::bmm", "aten::baddbmm", "aten::matmul",
            "aten::_mkldnn_matmul", "aten::mkldnn_linear")  # fmt: skip


def op_profile(fn: Callable[[], object]) -> tuple[float, str]:
    """One call of ``fn`` under torch.profiler: the share of self CPU time in matrix
    multiplies, and the five largest other ops with their shares."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    events = [e for e in prof.key_averages() if e.self_cpu_time_total > 0]
    total = sum(e.self_cpu_time_total for e in events) or 1.0
    gemm = sum(e.self_cpu_time_total for e in events if e.key in GEMM_OPS)
    others = sorted((e for e in events if e.key not in GEMM_OPS),
                    key=lambda e: -e.self_cpu_time_total)[:5]  # fmt: skip
    top = ", ".join(f"{e.key.removeprefix('aten::')} {e.self_cpu_time_total / total:.0%}"
                    for e in others)  # fmt: skip
    return gemm / total, top


def timed(fn: Callable[[], object], repeats: int) -> tuple[float, float]:
    """(median wall s, median process-CPU s) over ``repeats`` calls after one warm-up."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def matmul_rate(
    rows: int, width: int, dtype: torch.dtype, repeats: int = 20
) -> tuple[float, float]:
    """GFLOP per wall second and per process-CPU second of ``[rows, width] @ [width, width]``."""
    a = torch.randn(rows, width, dtype=dtype)
    b = torch.randn(width, width, dtype=dtype)
    wall, cpu = timed(lambda: [a @ b for _ in range(repeats)], 3)
    flop = 2 * rows * width * width * repeats
    return flop / wall / 1e9, flop / max(cpu, 1e-9) / 1e9


def flops_per_row(model: DynamicsModel, hidden: tuple[int, ...]) -> int:
    sizes = [model.in_features, *hidden, 2 * model.out_features]  # mean and log-var heads
    return 2 * sum(a * b for a, b in itertools.pairwise(sizes))


def build_planner(env_id: str, variant: str, settings: dict) -> tuple[PETSPlanner, TensorDict]:
    """The reference-setting planner (public API only, so that old trees run it too)."""
    task = get_task(env_id)
    model = DynamicsModel(task.obs_dim, task.action_dim, task=task, num_members=7,
                          num_elites=5, hidden_sizes=(200, 200, 200, 200), seed=0)
    model.ensemble.set_elites([0, 1, 2, 3, 4])
    low = -torch.ones(task.action_dim)
    menv = ModelEnv(model, task, action_low=low, action_high=-low, seed=0)
    kwargs = {"autocast_dtype": torch.bfloat16} if variant == "bf16" else {}
    planner = PETSPlanner(menv, seed=0, **settings, **kwargs)
    return planner, TensorDict({"observation": torch.zeros(task.obs_dim)}, [])


def worker(args: argparse.Namespace) -> None:
    """Time ``--repeats`` planner calls of each variant; print one JSON line per variant."""
    import torchrl_mbrl

    torch.set_num_threads(args.threads)
    settings = dict(REF, num_candidates=args.candidates, top_k=args.candidates // 10,
                    num_particles=args.particles)
    for variant in [v.strip() for v in args.variants.split(",") if v.strip()]:
        planner, td = build_planner(args.env, variant, settings)
        planner(td.clone())  # warm-up
        walls, cpus = [], []
        for _ in range(args.repeats):
            w, c = time.perf_counter(), time.process_time()
            planner(td.clone())
            walls.append(time.perf_counter() - w)
            cpus.append(time.process_time() - c)
        print(json.dumps(dict(variant=variant, walls=walls, cpus=cpus,
                              src=os.path.dirname(os.path.dirname(torchrl_mbrl.__file__)))),
              flush=True)


def compare(args: argparse.Namespace) -> None:
    """Alternate worker processes over the source trees in ``--compare``; print a table."""
    trees = [os.path.abspath(t) for t in args.compare]
    runs: dict[tuple[str, str], dict[str, list[float]]] = {}
    loads = []
    script = os.path.abspath(__file__)
    for rnd in range(args.rounds):
        order = trees if rnd % 2 == 0 else trees[::-1]  # alternate who goes first
        for tree in order:
            load = os.getloadavg()[0]
            env = dict(os.environ, PYTHONPATH=tree)
            cmd = [sys.executable, script, "--worker", "--env", args.env, "--threads",
                   str(args.threads), "--repeats", str(args.repeats), "--variants",
                   args.variants, "--candidates", str(args.candidates), "--particles",
                   str(args.particles)]
            out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
            for line in out.stdout.splitlines():
                row = json.loads(line)
                if os.path.abspath(row["src"]) != tree:
                    raise RuntimeError(f"worker imported {row['src']}, not {tree}")
                slot = runs.setdefault((tree, row["variant"]), {"walls": [], "cpus": []})
                slot["walls"] += row["walls"]
                slot["cpus"] += row["cpus"]
            loads.append(load)
            print(f"round {rnd} {tree}: load {load:.1f}", flush=True)
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    lines = [
        "| variant | tree | CPU s/action (median) | CPU s/action (min) | wall s/action (median) "
        "| calls |",
        "|---|---|---|---|---|---|",
    ]
    for variant in variants:
        base = None
        for tree in trees:
            r = runs[(tree, variant)]
            cpu, wall = statistics.median(r["cpus"]), statistics.median(r["walls"])
            rel = "" if base is None else f" ({100 * (cpu / base - 1):+.1f} % vs first)"
            base = cpu if base is None else base
            lines.append(f"| {variant} | `{tree}` | {cpu:.3f}{rel} | {min(r['cpus']):.3f} | "
                         f"{wall:.3f} | {len(r['cpus'])} |")
    lines.append("")
    lines.append(f"1-min load average at each worker start: {', '.join(f'{x:.1f}' for x in loads)}")
    print("\n".join(lines))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="mbrl/CartPoleSwingUp-v0")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--variants", default="fp32,bf16,compile,torchrl_cem",
                   help="comma list of fp32, bf16, compile, compile_bf16, torchrl_cem; a "
                        "'_nochunk' suffix turns off the ensemble's row chunking, '_nocache' "
                        "(before it) the cached bf16 weights")
    p.add_argument("--candidates", type=int, default=REF["num_candidates"])
    p.add_argument("--particles", type=int, default=REF["num_particles"])
    p.add_argument("--out", default=None, help="write a markdown results file here")
    p.add_argument("--compare", nargs="+", default=None, metavar="TREE",
                   help="source trees to time against each other in alternating worker "
                        "processes (fp32/bf16 variants only)")
    p.add_argument("--rounds", type=int, default=4, help="--compare: worker rounds per tree")
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        return worker(args)
    if args.compare:
        return compare(args)
    torch.set_num_threads(args.threads)
    load_before = os.getloadavg()
    task = get_task(args.env)
    hidden = (200, 200, 200, 200)
    model = DynamicsModel(task.obs_dim, task.action_dim, task=task, num_members=7,
                          num_elites=5, hidden_sizes=hidden, seed=0)
    model.ensemble.set_elites([0, 1, 2, 3, 4])
    low = -torch.ones(task.action_dim)
    menv = ModelEnv(model, task, action_low=low, action_high=-low, seed=0)
    obs = torch.zeros(task.obs_dim)
    td = TensorDict({"observation": obs}, [])
    settings = dict(REF, num_candidates=args.candidates, top_k=args.candidates // 10,
                    num_particles=args.particles)
    rows_per_action = (settings["num_candidates"] * settings["num_particles"]
                       * settings["planning_horizon"] * settings["optim_steps"])
    frow = flops_per_row(model, hidden)
    step_rows = settings["num_candidates"] * settings["num_particles"]
    per_member = step_rows // 5
    rates = {
        "fp32 [rows/member, 200] @ [200, 200]": matmul_rate(per_member, 200, torch.float32),
        "bf16 [rows/member, 200] @ [200, 200]": matmul_rate(per_member, 200, torch.bfloat16),
        "fp32 2048^2": matmul_rate(2048, 2048, torch.float32, repeats=3),
        "bf16 2048^2": matmul_rate(2048, 2048, torch.bfloat16, repeats=3),
    }
    results = []
    orig_forward = model.ensemble.forward
    orig_chunk = model.ensemble.inference_chunk_rows
    for variant in [v.strip() for v in args.variants.split(",") if v.strip()]:
        model.ensemble.forward = orig_forward
        model.ensemble.inference_chunk_rows = 0 if variant.endswith("_nochunk") else orig_chunk
        note = "ensemble row chunking off" if variant.endswith("_nochunk") else ""
        # "_nocache": autocast re-casts the weights at every call (no cached bf16 copy)
        model.ensemble.__dict__.pop("_inference_autocast_dtype", None)
        if "_nocache" in variant:
            model.ensemble._inference_autocast_dtype = lambda x: None
            note = ", ".join(filter(None, [note, "no cached low-precision weights"]))
        if variant == "torchrl_cem":
            planner = CEMPlanner(menv, settings["planning_horizon"], settings["optim_steps"],
                                 settings["num_candidates"], settings["top_k"])
            rows = settings["num_candidates"] * settings["planning_horizon"] * settings[
                "optim_steps"]
            note = "torchrl CEMPlanner: env.rollout per iteration, 1 particle per candidate"
        else:
            kwargs = {}
            if "bf16" in variant:
                kwargs["autocast_dtype"] = torch.bfloat16
            if "compile" in variant:
                try:
                    model.ensemble.forward = torch.compile(orig_forward, dynamic=False)
                except Exception as err:  # pragma: no cover - depends on the toolchain
                    results.append(
                        (variant, None, None, None, None, f"compile failed: {err}", None, "")
                    )
                    continue
            planner = PETSPlanner(menv, seed=0, **settings, **kwargs)
            rows = rows_per_action
        try:
            wall, cpu = timed(lambda pl=planner: pl(td.clone()), args.repeats)
        except Exception as err:  # record, don't hide, a variant that fails
            results.append(
                (variant, None, None, None, None, f"failed: {type(err).__name__}: {err}", None, "")
            )
            continue
        gflops, gflops_cpu = rows * frow / wall / 1e9, rows * frow / max(cpu, 1e-9) / 1e9
        share, top = op_profile(lambda pl=planner: pl(td.clone()))
        results.append((variant, wall, cpu, gflops, gflops_cpu, note, share, top))
        print(f"{variant:12s} {wall:7.3f} s/action wall  {cpu:7.3f} s CPU  {gflops:6.1f} GFLOP/s "
              f"{gflops_cpu:6.1f} GFLOP/CPU-s  GEMM {share:.0%} of self CPU time; then {top}",
              flush=True)  # fmt: skip
    model.ensemble.forward = orig_forward
    load_after = os.getloadavg()
    lines = [
        "# PETS planning latency per action",
        "",
        f"- command: `{' '.join([os.path.basename(sys.executable), *sys.argv])}`",
        f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
        f"- machine: {cpu_model()} (flags: {describe_flags(('avx2', 'avx512', 'amx'))}), "
        f"{os.cpu_count()} logical CPUs, "
        f"torch {torch.__version__}, {args.threads} torch threads",
        f"- load average before/after (1 min): {load_before[0]:.1f} / {load_after[0]:.1f} — "
        "the 2 cores were shared with other jobs, so wall times include their time slices; "
        "the CPU-time column is this process's own CPU time (all threads).",
        f"- env/task: {args.env}; ensemble 7 x 4 x 200 (5 elites), model input "
        f"{model.in_features}, output {model.out_features}; {frow / 1e3:.1f} kFLOP per row",
        f"- setting: {settings}; {rows_per_action:,} particle-steps per action "
        f"({rows_per_action * frow / 1e9:.0f} GFLOP of matmuls)",
        "",
        f"Dense matmul rate measured in the same run ({args.threads} thread(s)):",
        "",
        "| shape | GFLOP/s (wall) | GFLOP per CPU-second |",
        "|---|---|---|",
        *[f"| {k} | {w:.1f} | {c:.1f} |" for k, (w, c) in rates.items()],
        "",
        "GEMM share: matrix multiplies' share of the self CPU time of one planned action under "
        "torch.profiler; then the five largest other ops.",
        "",
        "| variant | wall s/action | CPU s/action | GFLOP/s (wall) | GFLOP per CPU-s | GEMM share "
        "| largest other ops | note |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for variant, wall, cpu, gflops, gflops_cpu, note, share, top in results:
        if wall is None:
            lines.append(f"| {variant} | - | - | - | - | - | - | {note} |")
        else:
            lines.append(
                f"| {variant} | {wall:.3f} | {cpu:.3f} | {gflops:.1f} | {gflops_cpu:.1f} "
                f"| {share:.0%} | {top} | {note} |"
            )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "a" if os.path.exists(args.out) else "w") as f:
            f.write(text + "\n")


if __name__ == "__main__":
    main()
