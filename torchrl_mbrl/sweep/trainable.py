"""The Tune function trainable: one trial = one run of an existing trainer.

The trial builds the agent through the registry (:mod:`torchrl_mbrl.registry`: the trainer's
own ``XConfig.for_env(env).replace(...)`` and constructor, as ``mbrl train`` does), writes its
normal run directory under ``<sweep>/runs/<trial_id>``, learns one unit at a time (a planned
episode, a PILCO trial, an MBPO epoch), reports each new row with ``tune.report`` and
attaches the trainer's own checkpoint file. A restarted trial (``tune.get_checkpoint()``) puts
that file back into the run directory and resumes it with the registry's ``resume``
(``Algo.load(run_dir)``), which rewrites ``progress.csv`` with exactly the checkpoint's rows:
no row is lost or duplicated.
"""

from __future__ import annotations

import json
import math
import shutil
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torchrl_mbrl
from torchrl_mbrl import registry
from torchrl_mbrl.runs.agent import Agent
from torchrl_mbrl.sweep.spec import TRIAL_SETTINGS, TrialSpec

__all__ = ["FAIL_ONCE_ENV", "learn_unit", "train_trial"]

#: Test hook: when this environment variable (read by ``run_sweep`` in the driver) names a file
#: that does not exist, a trial creates the file and raises right after its first checkpoint
#: (so one trial of the sweep fails once).
FAIL_ONCE_ENV = "TORCHRL_MBRL_SWEEP_FAIL_ONCE"

TRIAL_FILE = "trial.json"


def learn_unit(spec: TrialSpec, agent: Agent) -> int:
    """The budget one report covers: 1 episode / trial, or one MBPO epoch of env steps."""
    return registry.get(spec.algo).learn_unit(agent)


def _metrics(row: Mapping[str, Any], spec: TrialSpec, budget_done: int,
             restored_at: int) -> dict[str, Any]:
    """The row's numbers (bools as 0/1) plus the trial's identity, for ``tune.report``."""
    out: dict[str, Any] = {}
    for key, value in row.items():
        if isinstance(value, bool):
            out[key] = int(value)
        elif isinstance(value, (int, float)) and math.isfinite(value):
            out[key] = value
    out.update(budget_done=budget_done, restored_at=restored_at, run=spec.trial_id,
               algo=spec.algo, env=spec.env, seed=spec.seed, setting=spec.setting)
    return out


def train_trial(config: Mapping[str, Any]) -> None:
    """Tune function trainable (``config = {"trial": TrialSpec dict, "sweep": options}``).

    ``config["sweep"]`` holds ``runs_dir`` (absolute), ``threads`` (``torch.set_num_threads``,
    from ``--cpus-per-trial``), ``device`` and ``fail_once`` (the test hook's marker path).
    Each reported row carries ``run`` (the trial id), ``budget_done`` and ``restored_at``
    (the budget the trial was restored at, -1 for a trial that never restarted).
    """
    import torch
    from ray import tune

    spec = TrialSpec.from_dict(config["trial"])
    opts = config["sweep"]
    threads = int(opts.get("threads") or 1)
    torch.set_num_threads(threads)
    device = str(opts.get("device") or "cpu")
    run_dir = Path(opts["runs_dir"]) / spec.trial_id
    run_dir.mkdir(parents=True, exist_ok=True)
    algo = registry.get(spec.algo)
    checkpoint_name = algo.checkpoint_name()

    restored = tune.get_checkpoint()
    restored_at = -1
    if restored is not None:
        with restored.as_directory() as ckpt_dir:
            shutil.copyfile(Path(ckpt_dir) / checkpoint_name, run_dir / checkpoint_name)
        agent = algo.resume(run_dir, device=device, **TRIAL_SETTINGS)
        restored_at = int(agent.budget_done)
    else:
        # no checkpoint: a first attempt, or one that died before its first checkpoint, whose
        # partial files hold nothing to resume (the sweep itself refuses a rerun into its
        # folder unless it is resumed)
        agent = algo.build(spec.env, spec.config(), seed=spec.seed, device=device,
                           out_dir=run_dir, overwrite=True)
    # which checkout the worker imported (a cluster or a stale install would show here)
    info = {**spec.to_dict(), "code": str(Path(torchrl_mbrl.__file__).parent),
            "torch_threads": threads, "device": device}
    (run_dir / TRIAL_FILE).write_text(json.dumps(info, indent=2))
    total = int(getattr(agent.config, algo.budget_field))
    unit = algo.learn_unit(agent)
    fail_marker = opts.get("fail_once")
    while agent.budget_done < total:
        before, seen = agent.budget_done, len(agent.history)
        agent = algo.learn(agent, min(unit, total - before))
        new_rows = agent.history[seen:]
        if agent.budget_done == before and not new_rows:
            break  # the trainer ended the run itself (e.g. PILCO's stop_on_success)
        agent.write_checkpoint()
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copyfile(agent.checkpoint_path, Path(tmp) / checkpoint_name)
            for row in new_rows[:-1]:
                tune.report(_metrics(row, spec, agent.budget_done, restored_at))
            last = new_rows[-1] if new_rows else agent.history[-1]
            tune.report(_metrics(last, spec, agent.budget_done, restored_at),
                        checkpoint=tune.Checkpoint.from_directory(tmp))
        if fail_marker and not Path(fail_marker).exists():
            Path(fail_marker).write_text(spec.trial_id)
            raise RuntimeError(f"{FAIL_ONCE_ENV}: injected failure of {spec.trial_id} after "
                               f"budget {agent.budget_done}")
        if agent.budget_done == before:
            break
    agent.write_checkpoint()
