"""Learned termination (an extension, not original MBPO) vs Hopper-v5's registered Task.

Collects random-action Hopper-v5 transitions (``make_env``, the Task's observation), trains
:class:`torchrl_mbrl.models.TerminationModel` on the first ``--train`` of them (its defaults,
as MBPO uses it) and scores it against the Task's exact termination on the next ``--test``
held-out transitions: precision, recall and accuracy over terminal transitions.

Run:  python examples/benchmarks/mbpo_learned_termination.py --seeds 0 1 2
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from torchrl_mbrl.envs import get_task, make_env
from torchrl_mbrl.models import TerminationModel


def collect(steps: int, seed: int) -> tuple[torch.Tensor, ...]:
    env = make_env("Hopper-v5")
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    rows = []
    for _ in range(steps):
        action = rng.uniform(-1.0, 1.0, size=env.action_space.shape).astype(np.float32)
        nxt, _, terminated, truncated, _ = env.step(action)
        rows.append((obs, action, nxt, float(terminated)))
        obs = env.reset()[0] if terminated or truncated else nxt
    env.close()
    return tuple(torch.as_tensor(np.stack(c), dtype=torch.float32) for c in zip(*rows))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p.add_argument("--train", type=int, default=10_000)
    p.add_argument("--test", type=int, default=10_000)
    args = p.parse_args()
    torch.set_num_threads(1)
    task = get_task("Hopper-v5")
    print(
        "| seed | train rows (terminal) | test terminal | precision | recall | accuracy | fit s |"
    )
    print("|---|---|---|---|---|---|---|")
    for seed in args.seeds:
        obs, act, nxt, done = collect(args.train + args.test, seed)
        truth = task.termination(obs, act, nxt)
        assert torch.equal(truth.float(), done), "the Task must match the env's flag"
        model = TerminationModel(obs.shape[1], seed=seed)
        start = time.perf_counter()
        model.fit(nxt[: args.train], done[: args.train])
        fit_s = time.perf_counter() - start
        pred = model(None, None, nxt[args.train :])
        ref = truth[args.train :]
        tp = float((pred & ref).sum())
        print(
            f"| {seed} | {args.train} ({int(done[: args.train].sum())}) | {int(ref.sum())} | "
            f"{tp / max(float(pred.sum()), 1):.3f} | {tp / max(float(ref.sum()), 1):.3f} | "
            f"{float((pred == ref).float().mean()):.4f} | {fit_s:.1f} |"
        )


if __name__ == "__main__":
    main()
