"""``mbrl sweep``: run trials (algo x env x setting x seed) as Ray Tune trials.

Locally (the default) it starts an embedded Ray instance with ``num_cpus`` CPUs; with
``address`` the same trials run on an existing Ray cluster. Each trial is
:func:`~torchrl_mbrl.sweep.trainable.train_trial`. The sweep directory holds:

- ``sweep.json``: the marker and what was asked (the suite's trials and anchors, options);
- ``runs/<trial_id>/``: each trial's normal run directory (``config.json``, ``progress.csv``,
  ``agent.pt``/``agent.zip``, ``summary.json``, ``trial.json``);
- ``tune/``: Ray Tune's experiment (trial results and checkpoints; ``--resume`` restores it);
- ``summary.csv``, ``report.md``, ``curves.png``: :func:`~torchrl_mbrl.sweep.report.write_report`.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torchrl_mbrl
from torchrl_mbrl.sweep.spec import (
    ALGORITHMS,
    Suite,
    Target,
    expand_trials,
    load_suite,
    parse_grid,
    suite_names,
)
from torchrl_mbrl.sweep.trainable import FAIL_ONCE_ENV, train_trial

__all__ = ["RAY_MISSING", "SWEEP_FILE", "add_ray_arguments", "ray_options", "run_sweep",
           "sweep_cli"]

SWEEP_FILE = "sweep.json"
TUNE_NAME = "tune"
RAY_MISSING = (
    "mbrl sweep needs Ray Tune, an optional extra: pip install -e \".[sweep]\" (from a "
    "checkout) or pip install \"torchrl-mbrl[sweep]\" (it installs ray[tune]==2.60.1)."
)


def _import_ray() -> Any:
    try:
        import ray
        from ray import tune  # noqa: F401
    except ImportError as err:
        raise SystemExit(f"{RAY_MISSING} ({err})") from None
    return ray


def _package_dirs() -> list[str]:
    """The folders of this checkout's ``torchrl_mbrl`` and ``sb3_mbrl`` packages (the latter
    found with :func:`importlib.util.find_spec`, not imported: only the CLI may import it)."""
    dirs = [str(Path(torchrl_mbrl.__file__).resolve().parent)]
    spec = importlib.util.find_spec("sb3_mbrl")
    if spec is not None and spec.submodule_search_locations:
        dirs.append(str(Path(next(iter(spec.submodule_search_locations))).resolve()))
    return dirs


def _runtime_env(address: str | None) -> dict[str, Any]:
    """Workers import *this* code: locally via ``PYTHONPATH`` (the packages' parent folders);
    on a cluster the two package folders are shipped as ``py_modules`` (the cluster's Python
    needs the dependencies)."""
    if address is None:
        roots = [str(Path(d).parent) for d in _package_dirs()]
        parts = [*roots, *os.environ.get("PYTHONPATH", "").split(os.pathsep)]
        path = os.pathsep.join(dict.fromkeys(p for p in parts if p))
        return {"env_vars": {"PYTHONPATH": path}}
    return {"py_modules": _package_dirs()}


def run_sweep(
    suite: Suite,
    out_dir: str | os.PathLike[str],
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    cpus_per_trial: float = 1,
    gpus_per_trial: float = 0,
    max_concurrent: int | None = None,
    max_failures: int = 0,
    device: str | None = None,
    resume: bool = False,
    verbose: int = 1,
    report: bool = True,
) -> dict[str, Any]:
    """Run ``suite``'s trials on Ray Tune into ``out_dir``; returns a summary dict.

    Args:
        suite: the trials (:func:`~torchrl_mbrl.sweep.spec.load_suite`, or ad hoc via
            :func:`~torchrl_mbrl.sweep.spec.expand_trials`).
        out_dir: the sweep directory (on a filesystem every node sees, on a cluster).

    Keyword Args:
        address: a Ray cluster to join, as ``ray.init(address=...)`` takes it: ``"auto"``
            (``RAY_ADDRESS``, else the cluster ``ray start`` started on this node),
            ``"HOST:6379"`` (a GCS address) or ``"ray://HOST:10001"`` (Ray Client, needs
            ``ray[client]``); the two packages are shipped as ``runtime_env`` ``py_modules``.
            ``None``: start a new local Ray instance (``address="local"``: never another
            sweep's, whatever ``RAY_ADDRESS`` says) with ``num_cpus`` CPUs (default: all of
            this machine's).
        cpus_per_trial: CPUs Tune reserves per trial; also the trial's torch threads.
        gpus_per_trial: GPUs per trial (fractions allowed); > 0 puts the trainers on ``cuda``.
        max_concurrent: at most that many trials at once (default: as many as fit).
        max_failures: restarts of a failed trial (from its latest checkpoint) before it counts
            as errored.
        device: the trainers' torch device (default ``cuda`` with GPUs, else ``cpu``).
        resume: continue the sweep in ``out_dir`` (``Tuner.restore``): finished trials are
            kept, unfinished and errored ones resume from their latest checkpoints.
        verbose: Tune's verbosity (0-3).
        report: write the report at the end.
    """
    ray = _import_ray()
    from ray import tune

    out = Path(out_dir).resolve()
    marker = out / SWEEP_FILE
    if resume:
        if not marker.exists():
            raise FileNotFoundError(f"{out} is not a sweep directory (no {SWEEP_FILE}).")
        saved = json.loads(marker.read_text())
        suite = Suite.from_dict(saved["suite"])
        opts = saved["options"]
    else:
        if (out / TUNE_NAME).exists():
            raise FileExistsError(
                f"{out} already holds a sweep: continue it with --resume {out}, or pick a new "
                "--out."
            )
        if gpus_per_trial and device is None:
            device = "cuda"
        opts = {
            "cpus_per_trial": cpus_per_trial, "gpus_per_trial": gpus_per_trial,
            "max_concurrent": max_concurrent, "max_failures": max_failures,
            "device": device or "cpu", "threads": max(1, int(cpus_per_trial)),
            "num_cpus": num_cpus,
        }
        out.mkdir(parents=True, exist_ok=True)
        marker.write_text(json.dumps(
            {"format": 1, "suite": suite.to_dict(), "options": opts,
             "created": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}, indent=2,
        ))
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    if not ray.is_initialized():
        init: dict[str, Any] = {"runtime_env": _runtime_env(address), "log_to_driver": True}
        if address is None:
            # Ray starts its workers at nice +15, below every other process: on a shared
            # machine that starves the trials. They run at the driver's priority instead
            # (`nice mbrl sweep ...` lowers them all).
            os.environ.setdefault("RAY_worker_niceness", "0")
            # "local": always a new instance, never another sweep's
            num_cpus = num_cpus or opts.get("num_cpus") or os.cpu_count()
            init.update(address="local", num_cpus=num_cpus, include_dashboard=False)
        else:
            init["address"] = address
        ray.init(**init)
    trainable = tune.with_resources(
        train_trial, {"cpu": opts["cpus_per_trial"], "gpu": opts["gpus_per_trial"]}
    )
    sweep_opts = {"runs_dir": str(runs_dir), "threads": opts["threads"],
                  "device": opts["device"], "fail_once": os.environ.get(FAIL_ONCE_ENV)}
    param_space = {
        "trial": tune.grid_search([t.to_dict() for t in suite.trials]),
        "sweep": sweep_opts,
    }
    t0 = time.time()
    if resume:
        tuner = tune.Tuner.restore(
            str(out / TUNE_NAME), trainable, resume_unfinished=True, resume_errored=True,
            param_space=param_space,
        )
    else:
        tuner = tune.Tuner(
            trainable,
            param_space=param_space,
            tune_config=tune.TuneConfig(
                max_concurrent_trials=opts["max_concurrent"],
                trial_dirname_creator=lambda trial: trial.config["trial"]["algo"] + "-"
                + str(trial.trial_id),
            ),
            run_config=tune.RunConfig(
                name=TUNE_NAME, storage_path=str(out),
                failure_config=tune.FailureConfig(max_failures=opts["max_failures"]),
                checkpoint_config=tune.CheckpointConfig(num_to_keep=2),
                verbose=verbose,
            ),
        )
    results = tuner.fit()
    errors = [str(r.error) for r in results if r.error is not None]
    summary = {"trials": len(suite.trials), "errored": len(errors), "errors": errors,
               "wall_time_s": round(time.time() - t0, 1), "out": str(out)}
    if report:
        from torchrl_mbrl.sweep.report import write_report

        summary["report"] = {k: str(v) for k, v in write_report(out).items()}
    return summary


def add_ray_arguments(parser: argparse.ArgumentParser, *, max_failures: int = 0) -> None:
    """The options of :func:`run_sweep` that say where and how the trials run (``--address``,
    ``--num-cpus``, ``--cpus-per-trial``, ``--gpus-per-trial``, ``--max-concurrent``,
    ``--max-failures``, ``--device``, ``--verbose``): ``mbrl sweep``'s and every benchmark
    script's (:mod:`torchrl_mbrl.sweep.bench`); :func:`ray_options` reads them back."""
    parser.add_argument(
        "--address", default=None,
        help="join an existing Ray cluster instead of starting a new local Ray instance: "
        "'auto' (on a node of the cluster: RAY_ADDRESS, else the cluster `ray start` started "
        "there; none found is an error), 'HEAD:6379' (the head's GCS address, from a node "
        "of the cluster) or 'ray://HEAD:10001' (Ray Client, from outside the cluster; needs "
        "pip install 'ray[client]==2.60.1' here, and Ray documents it as limited for Tune: "
        "prefer running on the head node). This checkout's torchrl_mbrl and sb3_mbrl travel "
        "to the workers as runtime_env py_modules (their dependencies must be installed on "
        "the nodes); --out must be a directory at the same path on this machine and on every "
        "node (a shared filesystem)")
    parser.add_argument("--num-cpus", type=int, default=None,
                        help="CPUs of the local Ray instance (default: all of this machine's; "
                        "ignored with --address)")
    parser.add_argument("--cpus-per-trial", type=float, default=1,
                        help="CPUs reserved per trial; also its torch threads (default 1)")
    parser.add_argument("--gpus-per-trial", type=float, default=0,
                        help="GPUs per trial (fractions share a GPU); > 0 runs the trainers on "
                        "cuda")
    parser.add_argument("--max-concurrent", type=int, default=None,
                        help="at most this many trials at once (default: as many as the "
                        "resources fit)")
    parser.add_argument("--max-failures", type=int, default=max_failures,
                        help="restart a failed trial from its latest checkpoint up to this "
                        f"often (default {max_failures})")
    parser.add_argument("--device", default=None,
                        help="torch device of the trainers (default: cuda with "
                        "--gpus-per-trial, else cpu)")
    parser.add_argument("--verbose", type=int, default=1, help="Ray Tune's verbosity (0-3)")


def ray_options(args: argparse.Namespace) -> dict[str, Any]:
    """:func:`run_sweep`'s keywords from the options of :func:`add_ray_arguments`."""
    return {
        "address": args.address, "num_cpus": args.num_cpus,
        "cpus_per_trial": args.cpus_per_trial, "gpus_per_trial": args.gpus_per_trial,
        "max_concurrent": args.max_concurrent, "max_failures": args.max_failures,
        "device": args.device, "verbose": args.verbose,
    }


def _trials_from_args(args: argparse.Namespace, p: argparse.ArgumentParser) -> Suite:
    fixed = {k: v[0] for k, v in parse_grid(args.set or [], single=True).items()}
    if args.suite is not None:
        if args.algorithm or args.env or args.grid:
            p.error("--suite lists its own trials: drop ALGORITHM, --env and --grid "
                    "(--seeds and --set still apply)")
        suite = load_suite(args.suite, seeds=args.seeds)
        if fixed:
            trials = tuple(
                type(t)(t.algo, t.env, t.seed, (*t.overrides, *fixed.items()), t.setting,
                        t.target)
                for t in suite.trials
            )
            for t in trials:
                t.config()
            suite = Suite(suite.name, suite.description, trials, suite.anchors, suite.cost)
        return suite
    if not args.algorithm:
        p.error("name the algorithm(s) (e.g. mbrl sweep pets --env Pendulum-v1) or a --suite")
    unknown = [a for a in args.algorithm if a not in ALGORITHMS]
    if unknown:
        p.error(f"unknown algorithm(s) {unknown}: choose from {', '.join(ALGORITHMS)}")
    if not args.env:
        p.error("--env: at least one env id")
    target = None
    if args.threshold is not None:
        target = Target(key="return", threshold=args.threshold, within=args.within)
    trials = expand_trials(
        args.algorithm, args.env, args.seeds if args.seeds is not None else [0, 1, 2],
        grid=parse_grid(args.grid or []), fixed=fixed, target=target,
    )
    name = "+".join(args.algorithm)
    return Suite(name=name, description=f"mbrl sweep {name}", trials=tuple(trials))


def sweep_cli(argv: Sequence[str] | None = None) -> int:
    """``mbrl sweep``: parse ``argv``, run the sweep, write the report; returns the exit code."""
    p = argparse.ArgumentParser(
        prog="mbrl sweep",
        description=(
            "Run seeds x envs x settings of PETS / PILCO / MBPO / SAC (MBPO's baseline) as Ray "
            "Tune trials, each a normal run directory under OUT/runs, then write OUT/report.md, "
            "summary.csv and curves.png (mean and 95 % bootstrap CI over seeds). Examples: "
            "mbrl sweep pets --env Pendulum-v1 mbrl/CartPoleSwingUp-v0 --seeds 0 1 2 "
            "--grid planning_horizon=15,25 --out runs/sweeps/pendulum;  mbrl sweep --suite "
            f"smoke --out runs/sweeps/smoke. Shipped suites: {', '.join(suite_names())}."
        ),
    )
    p.add_argument("algorithm", nargs="*", metavar="ALGORITHM",
                   help=f"one or more of {', '.join(ALGORITHMS)} (sac: MBPO's SAC baseline, "
                   "same config and gradient steps, no model)")
    p.add_argument("--suite", default=None, help="a shipped suite name or a .toml file")
    p.add_argument("--env", nargs="+", default=None, help="env ids")
    p.add_argument("--seeds", nargs="+", type=int, default=None,
                   help="seeds (default 0 1 2; with --suite: replaces the suite's seeds)")
    p.add_argument("--grid", nargs="+", default=None, metavar="NAME=V1,V2",
                   help="config options to sweep (flat names: planning_horizon=15,25; lists "
                   "in brackets: hidden_sizes=[200,200],[64,64]); one group per grid point")
    p.add_argument("--set", nargs="+", default=None, metavar="NAME=VALUE",
                   help="config options fixed for every trial (not part of the group label)")
    p.add_argument("--threshold", type=float, default=None,
                   help="return threshold the report counts seeds against (ad hoc sweeps)")
    p.add_argument("--within", type=float, default=None,
                   help="... reached within this budget (episodes / trials / env steps)")
    p.add_argument("--out", default=None,
                   help="the sweep directory (default runs/sweeps/<suite or algorithms>)")
    p.add_argument("--resume", default=None, metavar="SWEEP_DIR",
                   help="continue an interrupted sweep (Tuner.restore): unfinished and errored "
                   "trials resume from their latest checkpoints")
    add_ray_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else [])
    if args.resume is not None:
        if args.suite or args.algorithm or args.env or args.out:
            p.error("--resume continues the saved sweep: drop the trial options and --out")
        summary = run_sweep(Suite("", "", ()), args.resume, address=args.address,
                            num_cpus=args.num_cpus, resume=True, verbose=args.verbose)
    else:
        suite = _trials_from_args(args, p)
        out = args.out or str(Path("runs") / "sweeps" / suite.name.replace("/", "_"))
        summary = run_sweep(suite, out, **ray_options(args))
    print(json.dumps({k: v for k, v in summary.items() if k != "errors"}, indent=2))
    for err in summary["errors"]:
        print("trial error:", err.splitlines()[0] if err else err)
    return 1 if summary["errored"] else 0
