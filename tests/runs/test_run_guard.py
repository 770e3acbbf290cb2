"""The run-directory guard: no silent overwrite, one writer per run directory (real processes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchrl_mbrl.cli import main
from torchrl_mbrl.runs.guard import (
    RunDirectoryExistsError,
    RunDirectoryLockedError,
    claim_run_dir,
    holds_run,
    next_free_run_dir,
)

ROOT = Path(__file__).resolve().parents[2]
# a PETS run of a few seconds: one random and one planned 10-step episode, a tiny model
TINY = ["--env", "Pendulum-v1", "--episodes", "1", "--max-episode-steps", "10", "--horizon",
        "3", "--iters", "1", "--candidates", "8", "--top-candidates", "2", "--particles", "2",
        "--ensemble-size", "2", "--elites", "2", "--hidden", "8", "--max-epochs", "2",
        "--no-progress", "--no-lenses"]


def _snapshot(run: Path) -> dict[str, bytes]:
    return {str(p.relative_to(run)): p.read_bytes() for p in sorted(run.rglob("*")) if p.is_file()}


def _mbrl(*args: str, cwd: Path | None = None) -> subprocess.Popen[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "torchrl_mbrl.cli", *args], cwd=cwd, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip


class TestRefusal:
    def test_a_second_run_into_a_finished_directory_is_refused_untouched(self, tmp_path, capsys):
        run = tmp_path / "run"
        assert main(["train", "pets", *TINY, "--out", str(run)]) == 0
        before = _snapshot(run)
        with pytest.raises(SystemExit) as exit_:
            main(["train", "pets", *TINY, "--seed", "1", "--out", str(run)])
        assert exit_.value.code == 2
        message = capsys.readouterr().err
        assert message.startswith("mbrl train pets: error: ") and "already holds a run" in message
        assert f"--resume {run}" in message and "--overwrite" in message
        assert "overwrite=True" in message
        assert _snapshot(run) == before, "a refused run changed the directory"

    def test_the_python_api_refuses_too(self, tmp_path):
        from torchrl_mbrl.pets import PETS

        run = tmp_path / "run"
        run.mkdir()
        (run / "progress.csv").write_text("episode,return\n0,1.0\n")
        before = _snapshot(run)
        with pytest.raises(RunDirectoryExistsError, match="overwrite=True"):
            PETS("Pendulum-v1", seed=0, out_dir=run, num_members=2, num_elites=2,
                 hidden_sizes=(8,), progress=False)
        assert _snapshot(run) == before

    def test_overwrite_replaces(self, tmp_path):
        run = tmp_path / "run"
        assert main(["train", "pets", *TINY, "--out", str(run)]) == 0
        (run / "sb3").mkdir()  # a derived folder of the old run goes too
        assert main(["train", "pets", *TINY, "--seed", "1", "--out", str(run),
                     "--overwrite"]) == 0
        assert json.loads((run / "summary.json").read_text())["seed"] == 1
        assert not (run / "sb3").exists()

    def test_resume_refuses_overwrite(self, tmp_path):
        run = tmp_path / "run"
        assert main(["train", "pets", *TINY, "--out", str(run)]) == 0
        with pytest.raises(SystemExit):
            main(["train", "pets", "--resume", str(run), "--overwrite"])

    def test_the_default_path_takes_the_next_free_name(self, tmp_path, monkeypatch, capsys):
        monkeypatch.chdir(tmp_path)
        for _ in range(3):
            assert main(["train", "pets", *TINY]) == 0
        out = capsys.readouterr().out
        names = sorted(p.name for p in (tmp_path / "runs" / "pets").iterdir())
        assert names == ["Pendulum-v1-s0", "Pendulum-v1-s0_1", "Pendulum-v1-s0_2"]
        assert "runs/pets/Pendulum-v1-s0_2" in out  # the chosen path is printed

    def test_next_free_run_dir_skips_only_directories_with_a_run(self, tmp_path):
        (tmp_path / "a").mkdir()
        assert next_free_run_dir(tmp_path / "a") == tmp_path / "a"  # empty: free
        (tmp_path / "a" / "config.json").write_text("{}")
        (tmp_path / "a_1").mkdir()
        (tmp_path / "a_1" / "agent.zip").write_bytes(b"")
        assert next_free_run_dir(tmp_path / "a") == tmp_path / "a_2"
        assert holds_run(tmp_path / "a_1") and not holds_run(tmp_path / "a_2")


# the same tiny PETS in Python keywords, and a PILCO run of a second
PETS_TINY = dict(num_members=2, num_elites=2, hidden_sizes=(8,), planning_horizon=3,
                 optim_steps=1, num_candidates=8, top_k=2, num_particles=2, max_episode_steps=10,
                 max_epochs=2, progress=False, lenses=False)
PILCO_TINY = dict(num_basis=3, opt_iters=1, horizon=5, gp_kwargs={"fit_iters": 5}, progress=False)


class TestPythonOverwrite:
    """``overwrite=True`` of the Python constructors (and ``from_config``) replaces a run; without
    it, a directory holding a run is refused untouched."""

    def test_pets_overwrite_replaces_a_run(self, tmp_path):
        from torchrl_mbrl.pets import PETS

        run = tmp_path / "run"
        PETS("Pendulum-v1", seed=0, out_dir=run, **PETS_TINY).learn(1)
        (run / "sb3").mkdir()  # a derived folder of the old run goes too
        before = _snapshot(run)
        with pytest.raises(RunDirectoryExistsError, match="overwrite=True"):
            PETS("Pendulum-v1", seed=1, out_dir=run, **PETS_TINY)
        assert _snapshot(run) == before, "a refused run changed the directory"
        agent = PETS("Pendulum-v1", seed=1, out_dir=run, overwrite=True, **PETS_TINY)
        for old in ("agent.pt", "summary.json", "sb3"):
            assert not (run / old).exists(), f"overwrite kept the old run's {old}"
        assert json.loads((run / "progress.json").read_text()) == []  # the new run's, empty
        agent.learn(1)
        assert json.loads((run / "summary.json").read_text())["seed"] == 1
        assert len(json.loads((run / "progress.json").read_text())) == 2  # its own rows only
        assert PETS.load(run).seed == 1

    def test_pilco_refuses_and_overwrites_the_same_way(self, tmp_path):
        from torchrl_mbrl.pilco import PILCO, PILCOConfig

        run = tmp_path / "run"
        PILCO("Pendulum-v1", seed=0, out_dir=run, **PILCO_TINY).learn(0)
        before = _snapshot(run)
        with pytest.raises(RunDirectoryExistsError, match="overwrite=True"):
            PILCO("Pendulum-v1", seed=1, out_dir=run, **PILCO_TINY)
        config = PILCOConfig.for_env("Pendulum-v1").replace(**PILCO_TINY)
        with pytest.raises(RunDirectoryExistsError, match="overwrite=True"):
            PILCO.from_config("Pendulum-v1", config, seed=1, out_dir=run)
        assert _snapshot(run) == before, "a refused run changed the directory"
        agent = PILCO.from_config("Pendulum-v1", config, seed=1, out_dir=run, overwrite=True)
        for old in ("agent.pt", "summary.json"):
            assert not (run / old).exists(), f"overwrite kept the old run's {old}"
        assert json.loads((run / "progress.json").read_text()) == []  # the new run's, empty
        agent.learn(0)
        assert json.loads((run / "summary.json").read_text())["seed"] == 1
        assert [r["trial"] for r in json.loads((run / "progress.json").read_text())] == [0]
        assert PILCO.load(run).seed == 1


class TestOneWriter:
    def test_a_second_process_fails_at_once_naming_the_holder(self, tmp_path):
        run = tmp_path / "run"
        # long enough (~30 s) to still run while the second process starts up
        first = _mbrl("train", "pets", *TINY, "--episodes", "12", "--max-episode-steps", "40",
                      "--out", str(run))
        deadline = time.monotonic() + 120
        while not (run / ".writer.json").exists():
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline, "the first run never claimed its directory"
            time.sleep(0.1)
        holder = json.loads((run / ".writer.json").read_text())["pid"]
        assert holder == first.pid
        start = time.monotonic()
        second = _mbrl("train", "pets", "--resume", str(run))
        _, err = second.communicate(timeout=120)
        elapsed = time.monotonic() - start
        assert second.returncode != 0
        assert f"PID {first.pid}" in err and "one writer per run directory" in err
        assert first.poll() is None, "the first run ended before the second was refused"
        assert elapsed < 30  # interpreter start-up and imports; the refusal itself is immediate
        _, err = first.communicate(timeout=600)
        assert first.returncode == 0, err
        rows = json.loads((run / "progress.json").read_text())
        assert [r["episode"] for r in rows] == list(range(len(rows))) and len(rows) == 13

    def test_a_killed_writer_leaves_no_stale_lock(self, tmp_path):
        run = tmp_path / "run"
        script = (
            "import os, signal\n"
            "from torchrl_mbrl.runs.guard import claim_run_dir\n"
            f"claim_run_dir({str(run)!r})\n"
            f"open({str(run / 'config.json')!r}, 'w').write('{{}}')\n"
            "os.kill(os.getpid(), signal.SIGKILL)\n"
        )
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        proc = subprocess.run([sys.executable, "-c", script], env=env, timeout=120)
        assert proc.returncode == -9
        assert (run / ".lock").exists()
        claim = claim_run_dir(run, resume=True)  # no stale-lock error
        assert claim.lock.is_locked

    def test_one_process_shares_its_claim(self, tmp_path):
        run = tmp_path / "run"
        a = claim_run_dir(run)
        (run / "config.json").write_text("{}")
        assert claim_run_dir(run, resume=True) is a
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        probe = (
            "from torchrl_mbrl.runs.guard import claim_run_dir, RunDirectoryLockedError\n"
            f"try:\n    claim_run_dir({str(run)!r}, resume=True)\n"
            "except RunDirectoryLockedError as e:\n    print('locked:', e)\n"
        )
        out = subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True,
                             text=True, timeout=120).stdout
        assert out.startswith("locked:") and f"PID {os.getpid()}" in out

    def test_a_locked_directory_is_refused_before_the_exists_check(self, tmp_path):
        run = tmp_path / "run"
        env = {**os.environ, "PYTHONPATH": str(ROOT)}
        holder = subprocess.Popen(
            [sys.executable, "-c",
             "import sys, time\nfrom torchrl_mbrl.runs.guard import claim_run_dir\n"
             f"claim_run_dir({str(run)!r})\nprint('held', flush=True)\ntime.sleep(60)\n"],
            env=env, stdout=subprocess.PIPE, text=True,
        )  # fmt: skip
        try:
            assert holder.stdout.readline().strip() == "held"
            with pytest.raises(RunDirectoryLockedError, match=f"PID {holder.pid}"):
                claim_run_dir(run, overwrite=True)
        finally:
            holder.kill()
            holder.wait()
