"""Throughput of the batched GaussianEnsemble at the PETS planning size, in achieved GFLOP/s.

Side by side in one run, on the same machine and thread count:

* ``dense``: one plain ``torch.mm`` per layer with the same GEMM shapes and FLOP count
  (all members' rows stacked, ``[E * n, in] @ [in, out]``): what the hardware does for this
  amount of matrix work when nothing is batched;
* ``square mm``: one square ``torch.mm`` of the same total FLOPs (a peak reference);
* ``batched``: :class:`~torchrl_mbrl.models.GaussianEnsemble` forward (one ``baddbmm`` per
  layer, activations, log-variance bounding);
* ``loop``: the same weights run member by member in a Python loop;
* the training step (forward, Gaussian NLL + bound regulariser + weight decay, backward,
  Adam) of :class:`~torchrl_mbrl.models.EnsembleTrainer`;

in float32 and under ``torch.autocast("cpu", dtype=torch.bfloat16)``, optionally with
``torch.compile``. FLOPs count only the linear layers' multiply-adds (2 per MAC; the backward
pass counts twice the forward).

Two row layouts: ``ts`` is what a TS1/TS∞ planner step evaluates (7000 particle rows grouped
by member, ``[7, 1000, in]``); ``all`` evaluates every member on all 7000 rows
(``[7, 7000, in]``, as ``predict``/``"expectation"`` do).

Run::

    OMP_NUM_THREADS=2 python examples/benchmarks/ensemble_speed.py --threads 2 \\
        --output examples/benchmarks/results/ensemble_speed.md
"""

from __future__ import annotations

import argparse
import copy
import datetime
import os
import statistics
import sys
import time
from collections.abc import Callable
from functools import partial

import torch

from torchrl_mbrl._common.hardware import cpu_model, describe_flags
from torchrl_mbrl.models import EnsembleTrainer, GaussianEnsemble


def linear_macs(model: GaussianEnsemble) -> int:
    """Multiply-adds per row per member of the trainable layers (prior excluded)."""
    return sum(layer.in_features * layer.out_features for layer in model.layers)


def _autocast(dtype: torch.dtype | None) -> torch.autocast:
    return torch.autocast("cpu", dtype=dtype or torch.float32, enabled=dtype is not None)


def _dense(inputs: list[torch.Tensor], weights: list[torch.Tensor]) -> None:
    for a, w in zip(inputs, weights):
        torch.mm(a, w)


@torch.no_grad()
def _forward(model: torch.nn.Module, x: torch.Tensor, dtype: torch.dtype | None) -> None:
    with _autocast(dtype):
        model(x)


@torch.no_grad()
def _loop(
    weights: list[tuple[torch.Tensor, torch.Tensor]], x: torch.Tensor, dtype: torch.dtype | None
) -> None:
    with _autocast(dtype):
        for e in range(x.shape[0]):
            h = x[e]
            for i, (w, b) in enumerate(weights):
                h = torch.addmm(b[e], h, w[e])
                if i < len(weights) - 1:
                    h = torch.nn.functional.silu(h)


def _train_step(
    trainer: EnsembleTrainer, x: torch.Tensor, y: torch.Tensor, dtype: torch.dtype | None
) -> None:
    with _autocast(dtype):
        loss = trainer.loss(x, y)
    trainer.optimizer.zero_grad(set_to_none=True)
    loss.backward()
    trainer.optimizer.step()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--members", type=int, default=7)
    p.add_argument("--rows", type=int, default=7000, help="particle rows per planner step")
    p.add_argument("--hidden", type=int, default=200)
    p.add_argument("--layers", type=int, default=4)
    p.add_argument("--in-features", type=int, default=24, help="e.g. HalfCheetah 18 obs + 6 act")
    p.add_argument("--out-features", type=int, default=18)
    p.add_argument("--train-rows", type=int, default=256, help="rows per member per train step")
    p.add_argument("--threads", type=int, default=torch.get_num_threads())
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--inner", type=int, default=5)
    p.add_argument("--compile", action="store_true", help="also time torch.compile")
    p.add_argument("--output", type=str, default=None, help="write a markdown report here")
    args = p.parse_args(argv)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    E = args.members
    model = GaussianEnsemble(
        args.in_features, args.out_features, E, (args.hidden,) * args.layers, seed=0
    ).eval()
    macs = linear_macs(model)
    layouts = {"ts": args.rows // E, "all": args.rows}
    # (layout, what, dtype, fn, flops); timed in interleaved rounds so that a change in the
    # machine's load hits every variant alike.
    items: list[tuple[str, str, str, Callable[[], object], float]] = []
    weights = [(layer.weight.detach(), layer.bias.detach()) for layer in model.layers]
    for layout, n in layouts.items():
        x = torch.randn(E, n, args.in_features)
        flops = 2.0 * macs * E * n
        dense_ws = [w[0].contiguous() for w, _ in weights]
        dense_in = [torch.randn(E * n, w.shape[0]) for w in dense_ws]
        side = round((flops / 2) ** (1 / 3))
        sq_a, sq_b = torch.randn(side, side), torch.randn(side, side)
        for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
            lp = dtype or torch.float32
            tag = name + (" autocast" if dtype else "")
            dense = partial(_dense, [a.to(lp) for a in dense_in], [w.to(lp) for w in dense_ws])
            items.append((layout, "dense mm (same shapes)", name, dense, flops))
            items.append(
                (
                    layout,
                    "square mm (same FLOPs)",
                    name,
                    partial(torch.mm, sq_a.to(lp), sq_b.to(lp)),
                    2.0 * side**3,
                )
            )
            items.append(
                (layout, "batched ensemble forward", tag, partial(_forward, model, x, dtype), flops)
            )
            if dtype is not None:
                # Weights stored in bf16: no per-call weight casts.
                items.append(
                    (
                        layout,
                        "batched ensemble forward",
                        "bf16 weights",
                        partial(_forward, copy.deepcopy(model).to(dtype), x.to(dtype), None),
                        flops,
                    )
                )
            items.append(
                (layout, "loop over members forward", tag, partial(_loop, weights, x, dtype), flops)
            )

    # Training step at the trainer's minibatch size and at the planning size.
    for layout, n in (("train", args.train_rows), ("ts", args.rows // E)):
        for name, dtype in (("fp32", None), ("bf16 autocast", torch.bfloat16)):
            train_model = GaussianEnsemble(
                args.in_features, args.out_features, E, (args.hidden,) * args.layers, seed=0
            )
            trainer = EnsembleTrainer(train_model, seed=0)
            x = torch.randn(E, n, args.in_features)
            y = torch.randn(E, n, args.out_features)
            items.append(
                (
                    layout,
                    "batched train step",
                    name,
                    partial(_train_step, trainer, x, y, dtype),
                    3 * 2.0 * macs * E * n,
                )
            )

    compile_note = "not run (pass --compile)"
    if args.compile:
        x = torch.randn(E, layouts["ts"], args.in_features)
        try:
            compiled = torch.compile(model, dynamic=False)
            start = time.perf_counter()
            _forward(compiled, x, None)
            _forward(compiled, x, torch.bfloat16)
            compile_s = time.perf_counter() - start
            flops = 2.0 * macs * x.shape[0] * x.shape[1]
            items.append(
                ("ts", "compiled forward", "fp32", partial(_forward, compiled, x, None), flops)
            )
            items.append(
                (
                    "ts",
                    "compiled forward",
                    "bf16 autocast",
                    partial(_forward, compiled, x, torch.bfloat16),
                    flops,
                )
            )
            compile_note = (
                f"compiled with inductor (first calls incl. compilation: {compile_s:.0f} s)"
            )
        except Exception as err:  # report, do not crash the benchmark
            compile_note = f"failed: {type(err).__name__}: {str(err).splitlines()[0][:200]}"
    print("torch.compile:", compile_note, flush=True)

    for _, _, _, fn, _ in items:  # warmup
        fn()
        fn()
    times: list[list[float]] = [[] for _ in items]
    for r in range(args.repeats):
        for i, (_, _, _, fn, _) in enumerate(items):
            start = time.perf_counter()
            for _ in range(args.inner):
                fn()
            times[i].append((time.perf_counter() - start) / args.inner)
        print(f"round {r + 1}/{args.repeats} done", flush=True)
    rows: list[tuple[str, str, str, float, float]] = []  # layout, what, dtype, ms, gflops
    for (layout, what, dtype, _, flops), ts in zip(items, times):
        sec = statistics.median(ts)
        rows.append((layout, what, dtype, sec * 1e3, flops / sec / 1e9))
        print(
            f"{layout:5s} {what:28s} {dtype:13s} {sec * 1e3:9.2f} ms "
            f"{flops / sec / 1e9:8.1f} GFLOP/s"
        )
    dense_rate = {(r[0], r[2]): r[4] for r in rows if r[1] == "dense mm (same shapes)"}
    ratios = []
    for layout, what, dtype, _, rate in rows:
        ref = dense_rate.get((layout, dtype.split()[0]))
        if ref and what != "dense mm (same shapes)" and "train" not in what:
            ratios.append(f"{layout} {what} {dtype}: {100 * rate / ref:.0f} % of dense")
    print("\n".join(ratios))

    if args.output:
        load = os.getloadavg()
        lines = [
            "# GaussianEnsemble throughput",
            "",
            f"Command: `OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', '?')} python "
            f"{' '.join(['examples/benchmarks/ensemble_speed.py', *sys.argv[1:]])}`",
            "",
            f"Date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M UTC}. "
            f"Machine: {cpu_model()}, {os.cpu_count()} logical CPUs, flags: "
            f"{describe_flags(('amx', 'avx512_bf16', 'avx512f'))}; "
            f"torch {torch.__version__}, {args.threads} thread(s). Load average at the end "
            f"(1/5/15 min): {load[0]:.1f}/{load[1]:.1f}/{load[2]:.1f}.",
            "",
            f"Model: {E} members, {args.layers}x{args.hidden} SiLU hidden, in={args.in_features}, "
            f"out={args.out_features} (mean + log-var head = {2 * args.out_features}); "
            f"{macs} MACs per row per member. `ts`: {args.rows} rows grouped as "
            f"[{E}, {layouts['ts']}, in]; `all`: [{E}, {args.rows}, in]; `train`: "
            f"[{E}, {args.train_rows}, in] minibatch. torch.compile: {compile_note}.",
            "",
            "| layout | what | dtype | ms / call | GFLOP/s |",
            "| --- | --- | --- | ---: | ---: |",
        ]
        lines += [f"| {a} | {b} | {c} | {d:.2f} | {e:.1f} |" for a, b, c, d, e in rows]
        lines += ["", "Rate relative to the dense matmul of the same shapes and dtype:", ""]
        lines += [f"- {r}" for r in ratios]
        with open(args.output, "w") as f:
            f.write("\n".join(lines) + "\n")
        print("wrote", args.output)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
