"""Fault injection for PETS and PILCO: NaN/inf at env step k, an env that crashes, a disk that
fills up, damaged and foreign files, and files that try to run code on load."""

from __future__ import annotations

import errno
import json
import os
import pickle
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
import torch

import torchrl_mbrl._common.serialization as tio
from torchrl_mbrl._common.nonfinite import NonFiniteError
from torchrl_mbrl._common.serialization import CheckpointError
from torchrl_mbrl.envs import make_env
from torchrl_mbrl.models import DynamicsModel
from torchrl_mbrl.pets import PETS
from torchrl_mbrl.pilco import PILCO
from torchrl_mbrl.pilco.setups import get_setup

PETS_TINY: dict[str, Any] = dict(
    num_members=2, num_elites=2, hidden_sizes=(16,), planning_horizon=3, optim_steps=1,
    num_candidates=8, top_k=2, num_particles=2, progress=False, max_episode_steps=6,
    trainer_kwargs={"max_epochs": 2, "min_steps": 0},
)
PILCO_TINY: dict[str, Any] = dict(
    num_basis=3, opt_iters=1, horizon=10, progress=False, gp_kwargs={"fit_iters": 5}
)
# First fit: PETS after its 6-step random episode, PILCO after its 40-step random rollout.
FIRST_FIT = {"pets": 6, "pilco": 40}


class FaultAt(gym.Wrapper):
    """Corrupts (or crashes) the ``k``-th ``step`` call, counted from 0 over all episodes."""

    def __init__(self, env: gym.Env, k: int, fault: str) -> None:
        super().__init__(env)
        self.k, self.fault, self.count = k, fault, 0

    def step(self, action: Any) -> tuple[Any, ...]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self.count == self.k:
            if self.fault == "raise":
                raise RuntimeError("simulated env crash")
            obs = np.array(obs, dtype=np.float64)
            if self.fault == "nan_obs":
                obs[2] = np.nan  # Pendulum's angular velocity
            elif self.fault == "inf_sin":
                obs[1] = np.inf  # sin(theta): arctan2 would make a finite, wrong angle of it
            elif self.fault == "nan_reward":
                reward = float("nan")
            obs = obs.astype(np.float32)
        self.count += 1
        return obs, reward, terminated, truncated, info


def build(algo: str, k: int, fault: str, out_dir: Path | None = None, **kwargs: Any):
    if algo == "pets":
        env = FaultAt(make_env("Pendulum-v1", seed=0), k, fault)
        agent: Any = PETS(env, seed=0, out_dir=out_dir, **PETS_TINY, **kwargs)
    else:
        env = FaultAt(get_setup("Pendulum-v1").make(0), k, fault)
        agent = PILCO(env, seed=0, out_dir=out_dir, **PILCO_TINY, **kwargs)
    env.count = 0  # PETS probes the env for info["is_success"] with one step when built
    return agent


def learn(agent: Any, n: int = 1) -> Any:
    return agent.learn(n).history  # learn() returns the agent (SB3 style)


def stored_rows(agent: Any) -> int:
    if isinstance(agent, PETS):
        return len(agent._obs)
    return sum(len(x) for x in agent.inputs)


def learned_weights_finite(agent: Any) -> bool:
    module = agent.model if isinstance(agent, PETS) else agent.controller
    return all(torch.isfinite(p).all() for p in module.parameters())


ALGOS = ["pets", "pilco"]
FAULTS = [("nan_obs", "next_obs"), ("inf_sin", "next_obs"), ("nan_reward", "reward")]


class TestNonFiniteAtCollection:
    @pytest.mark.parametrize("algo", ALGOS)
    @pytest.mark.parametrize("when", ["before_fit", "after_fit"])
    @pytest.mark.parametrize(("fault", "field"), FAULTS)
    def test_raise_names_env_step_and_field(self, algo, when, fault, field) -> None:
        k = FIRST_FIT[algo] + 2 if when == "after_fit" else 3
        agent = build(algo, k, fault)
        with pytest.raises(NonFiniteError) as err:
            learn(agent, 1)
        msg = str(err.value)
        assert "Pendulum-v1" in msg and f"env step {k}" in msg and f"non-finite {field}" in msg
        # Nothing learned from it: only transitions before step k were stored (PETS stores
        # each step, PILCO a rollout once it is complete).
        expected = k if algo == "pets" else (0 if when == "before_fit" else FIRST_FIT[algo])
        assert stored_rows(agent) == expected
        assert learned_weights_finite(agent)

    @pytest.mark.parametrize("algo", ALGOS)
    @pytest.mark.parametrize("fault", ["nan_obs", "inf_sin", "nan_reward"])
    def test_drop_counts_and_keeps_training(self, algo, fault) -> None:
        k = FIRST_FIT[algo] + 2
        agent = build(algo, k, fault, on_nonfinite="drop")
        rows = learn(agent, 1)
        assert sum(r["nonfinite_dropped"] for r in rows) == 1
        assert rows[0]["nonfinite_dropped"] == 0
        if algo == "pets":
            data = torch.cat([t.reshape(len(t), -1) for t in agent.dataset()], dim=1)
        else:
            data = torch.as_tensor(np.concatenate(agent.inputs + agent.targets, axis=None))
        assert torch.isfinite(data).all()
        assert learned_weights_finite(agent)

    def test_pilco_checks_the_raw_observation_not_the_angle(self) -> None:
        # The arctan2 state conversion maps sin=inf to a finite angle: the check must come first.
        obs = np.array([0.5, np.inf, 0.0])
        assert np.isfinite(get_setup("Pendulum-v1").state(obs)).all()
        agent = build("pilco", 5, "inf_sin")
        with pytest.raises(NonFiniteError, match="non-finite next_obs at env step 5"):
            agent.learn(1)

    @pytest.mark.parametrize("algo", ALGOS)
    def test_bad_option_refused(self, algo) -> None:
        with pytest.raises(ValueError, match="on_nonfinite"):
            build(algo, 0, "none", on_nonfinite="ignore")


def _checkpoint(algo: str, run: Path) -> Path:
    return run / "agent.pt"


def _load(algo: str, path: Path) -> Any:
    return PETS.load(path, progress=False) if algo == "pets" else PILCO.load(path, progress=False)


class TestCrashesAndWrites:
    @pytest.mark.parametrize("algo", ALGOS)
    def test_env_crash_leaves_a_readable_run_dir_and_checkpoint(self, algo, tmp_path) -> None:
        run = tmp_path / "run"
        agent = build(algo, FIRST_FIT[algo] + 2, "raise", out_dir=run)
        with pytest.raises(RuntimeError, match="simulated env crash"):
            agent.learn(2)
        rows = json.loads((run / "progress.json").read_text())
        assert len(rows) == 1  # the random phase, logged before the crash
        loaded = _load(algo, _checkpoint(algo, run))
        assert loaded.env_steps == FIRST_FIT[algo]
        assert not [p.name for p in run.iterdir() if p.name.endswith(".tmp")]

    @pytest.mark.parametrize("algo", ALGOS)
    def test_disk_full_keeps_the_previous_files(self, algo, tmp_path, monkeypatch) -> None:
        run = tmp_path / "run"
        agent = build(algo, 10**6, "none", out_dir=run)
        agent.learn(1)
        steps = agent.env_steps
        before = {p.name: p.read_bytes() for p in run.iterdir()}
        real_fdopen = os.fdopen

        class HalfWritten:
            """A file object that writes part of the data, then reports a full disk."""

            def __init__(self, f: Any) -> None:
                self.f = f

            def write(self, data: Any) -> int:
                self.f.write(data[: len(data) // 2])
                raise OSError(errno.ENOSPC, "No space left on device")

            def __getattr__(self, name: str) -> Any:
                return getattr(self.f, name)

            def __enter__(self) -> HalfWritten:
                return self

            def __exit__(self, *exc: Any) -> None:
                self.f.close()

        monkeypatch.setattr(tio.os, "fdopen", lambda *a, **k: HalfWritten(real_fdopen(*a, **k)))
        with pytest.raises(OSError) as err:
            agent.learn(1)
        assert err.value.errno == errno.ENOSPC
        monkeypatch.undo()
        after = {p.name: p.read_bytes() for p in run.iterdir()}
        assert after == before  # nothing half-written, no temp files left
        assert _load(algo, _checkpoint(algo, run)).env_steps == steps < agent.env_steps

    @pytest.mark.parametrize("algo", ALGOS)
    def test_dead_run_dir_found_before_the_next_episode(self, algo, tmp_path) -> None:
        import shutil

        run = tmp_path / "run"
        agent = build(algo, 10**6, "none", out_dir=run)
        agent.learn(1)
        steps = agent.env_steps
        shutil.rmtree(run)  # the run dir disappears (unmounted, deleted)
        with pytest.raises(OSError, match="is not writable"):
            agent.learn(1)
        assert agent.env_steps == steps  # refused before running another episode

    @pytest.mark.parametrize("algo", ALGOS)
    def test_unwritable_out_refused_before_training(self, algo, tmp_path) -> None:
        blocker = tmp_path / "a_file"
        blocker.write_text("")
        with pytest.raises(OSError):
            build(algo, 10**6, "none", out_dir=blocker / "run")

    def test_pets_checkpoints_every_episode(self, tmp_path) -> None:
        run = tmp_path / "run"
        agent = build("pets", 10**6, "none", out_dir=run)
        agent.learn(1)
        assert PETS.load(run / "agent.pt", progress=False).episodes_done == 2
        agent.learn(1)
        loaded = PETS.load(run / "agent.pt", progress=False)
        assert loaded.episodes_done == 3 and len(loaded.history) == 3
        assert loaded.history == agent.history


class Payload:
    """Unpickling this touches a marker file: proof that loading ran code."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, ...]:
        return (Path.touch, (self.marker,))


def _loader(name: str):
    return {
        "PETS.load": lambda p: PETS.load(p),
        "PILCO.load": lambda p: PILCO.load(p),
        "DynamicsModel.load": lambda p: DynamicsModel.load(p),
    }[name]


LOADERS = ["PETS.load", "PILCO.load", "DynamicsModel.load"]


class TestFiles:
    @pytest.mark.parametrize("loader", LOADERS)
    @pytest.mark.parametrize("container", ["torch_zip", "raw_pickle"])
    def test_crafted_pickle_does_not_run(self, loader, container, tmp_path) -> None:
        marker = tmp_path / "pwned"
        path = tmp_path / "evil.pt"
        state = {"config": {"algo": "pets"}, "x": Payload(marker)}
        if container == "torch_zip":
            torch.save(state, path)
        else:
            path.write_bytes(pickle.dumps(state))
        with pytest.raises(CheckpointError, match="safe loading refuses"):
            _loader(loader)(path)
        assert not marker.exists()

    @pytest.fixture(scope="class")
    def files(self, tmp_path_factory) -> dict[str, Path]:
        d = tmp_path_factory.mktemp("files")
        pets = build("pets", 10**6, "none")
        pets.learn(1)
        pilco = build("pilco", 10**6, "none")
        pilco.learn(1)
        return {
            "PETS.load": pets.save(d / "model.pt"),
            "PILCO.load": pilco.save(d / "pilco.pt"),
            "DynamicsModel.load": DynamicsModel(3, 1, num_members=2, num_elites=2,
                                                hidden_sizes=(8,), seed=0).save(d / "dyn.pt"),
        }

    @pytest.mark.parametrize("loader", LOADERS)
    @pytest.mark.parametrize("other", LOADERS)
    def test_wrong_algorithm_names_the_right_loader(self, files, loader, other) -> None:
        import re

        if loader == other:  # its own file: read, and built as that loader's class
            loaded = _loader(loader)(files[other])
            assert type(loaded) is {"PETS.load": PETS, "PILCO.load": PILCO,
                                    "DynamicsModel.load": DynamicsModel}[loader]
            return
        with pytest.raises(CheckpointError, match=re.escape(f"use {other} instead of {loader}")):
            _loader(loader)(files[other])

    @pytest.mark.parametrize("loader", LOADERS)
    @pytest.mark.parametrize("keep", [0.0, 0.5, 0.98])
    def test_truncated_file_says_so(self, files, loader, keep, tmp_path) -> None:
        data = files[loader].read_bytes()
        cut = tmp_path / "cut.pt"
        cut.write_bytes(data[: int(len(data) * keep)])
        with pytest.raises(CheckpointError, match="truncated or corrupt") as err:
            _loader(loader)(cut)
        assert "empty" in str(err.value) or "cut short" in str(err.value)

    def test_missing_entries_name_the_saving_version(self, files, tmp_path) -> None:
        state = torch.load(files["PETS.load"], weights_only=True)
        del state["counters"]
        state[tio._FORMAT_KEY]["version"] = "0.0.1"
        torch.save(state, tmp_path / "old.pt")
        with pytest.raises(CheckpointError, match=r"saved by torchrl_mbrl 0\.0\.1 without"):
            PETS.load(tmp_path / "old.pt")

    def test_files_load_with_weights_only(self, files) -> None:
        for path in files.values():
            torch.load(path, weights_only=True)  # every file this project writes


_SCRIPT = textwrap.dedent(
    """
    import hashlib, sys, torch
    sys.path.insert(0, {root!r})
    sys.path.insert(0, {tests!r})
    torch.set_num_threads(1)
    from test_reliability import build
    out = []
    for algo in ("pets", "pilco"):
        agent = build(algo, 10**6, "none")
        rows = agent.learn(1).history
        module = agent.model if algo == "pets" else agent.controller
        h = hashlib.sha256()
        for v in module.state_dict().values():
            h.update(v.detach().cpu().numpy().tobytes())
        out.append(repr([r["return"] for r in rows]) + h.hexdigest())
    print("|".join(out))
    """
)


def test_same_seed_bit_identical_across_processes(tmp_path) -> None:
    root = str(Path(__file__).resolve().parents[2])
    script = _SCRIPT.format(root=root, tests=str(Path(__file__).parent))
    runs = [
        subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                       check=True, timeout=300).stdout.strip().splitlines()[-1]
        for _ in range(2)
    ]
    assert runs[0] == runs[1]

