"""The run-directory guard: a run is never silently overwritten, and has one writer at a time.

Every agent that writes a run directory (``out_dir=``, ``mbrl train``, a sweep trial) claims it
through :func:`claim_run_dir`:

- a directory that already holds a run (:func:`holds_run`: its ``config.json``, history,
  summary or checkpoint) is refused with :class:`RunDirectoryExistsError`, which names the two
  ways on (``--resume DIR`` / ``load``, or ``--overwrite`` / ``overwrite=True``); the refused
  run touches nothing in the directory;
- the claim holds an OS advisory lock (:mod:`filelock`) on ``DIR/.lock`` for as long as an
  agent of this process writes there. A second process claiming the directory fails at once
  with :class:`RunDirectoryLockedError` naming the holder's PID. The operating system drops
  the lock when the holding process ends, however it ends (``kill -9`` included), so a
  killed run resumes without a stale-lock error.

Within one process, agents writing the same directory share the lock (a script that builds an
agent and then loads it back): the lock is between processes; the refusal holds everywhere.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import threading
import time
import weakref
from pathlib import Path
from typing import Any

from filelock import FileLock, Timeout

__all__ = [
    "LOCK_FILE",
    "RUN_FILES",
    "WRITER_FILE",
    "RunDirectoryExistsError",
    "RunDirectoryLockedError",
    "claim_run_dir",
    "holds_run",
    "next_free_run_dir",
    "release",
    "release_with",
]

#: the files whose presence means a directory holds a run (any algorithm's)
RUN_FILES: tuple[str, ...] = (
    "config.json", "progress.csv", "progress.json", "summary.json", "agent.pt", "agent.zip",
)  # fmt: skip
#: what an overwrite removes besides :data:`RUN_FILES` (the curve, SB3's logs, a sweep trial's
#: spec, the per-run lens report)
_DERIVED: tuple[str, ...] = ("learning_curve.png", "sb3", "trial.json", "lens_report")
LOCK_FILE = ".lock"
#: who holds the lock: ``{"pid", "host", "since"}``, written after the lock is taken
WRITER_FILE = ".writer.json"


class RunDirectoryExistsError(FileExistsError):
    """The run directory already holds a run and neither resume nor overwrite was asked."""


class RunDirectoryLockedError(RuntimeError):
    """Another process is writing the run directory."""


class _Claim:
    """One process's lock on one run directory, shared by every agent writing there."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.lock = FileLock(str(path / LOCK_FILE))
        self.users = 0


_CLAIMS: dict[Path, _Claim] = {}
_CLAIMS_LOCK = threading.Lock()


def holds_run(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a directory with any of :data:`RUN_FILES` in it.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> holds_run(d), holds_run(d / "missing")
        (False, False)
        >>> _ = (d / "config.json").write_text("{}")
        >>> holds_run(d)
        True
    """
    path = Path(path)
    return path.is_dir() and any((path / name).exists() for name in RUN_FILES)


def next_free_run_dir(path: str | os.PathLike[str]) -> Path:
    """``path`` if it holds no run, else the first of ``path_1``, ``path_2``, ... that holds none.

    Examples:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()) / "Pendulum-v1-s0"
        >>> next_free_run_dir(d).name
        'Pendulum-v1-s0'
        >>> d.mkdir(); _ = (d / "progress.csv").write_text("")
        >>> next_free_run_dir(d).name
        'Pendulum-v1-s0_1'
    """
    path = Path(path)
    candidate, n = path, 0
    while holds_run(candidate):
        n += 1
        candidate = path.with_name(f"{path.name}_{n}")
    return candidate


def _holder(path: Path) -> str:
    """The holder named in ``WRITER_FILE`` ("PID 123 on host, since ..."), or what is known."""
    try:
        info = json.loads((path / WRITER_FILE).read_text())
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(float(info["since"])))
        return f"PID {info['pid']} on {info['host']} (since {since})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another process (its PID is not recorded yet)"


def _refusal(path: Path) -> str:
    found = ", ".join(n for n in RUN_FILES if (path / n).exists())
    return (
        f"{path} already holds a run (its {found}). To continue it: `mbrl train ALGO --resume "
        f"{path}` (Python: `Algo.load({str(path)!r})`). To replace it: `--overwrite` (Python: "
        "`overwrite=True`). Or choose another --out."
    )


def _clear(path: Path) -> None:
    for name in (*RUN_FILES, *_DERIVED):
        target = path / name
        if target.is_dir() and not target.is_symlink():
            shutil.rmtree(target)
        elif target.exists() or target.is_symlink():
            target.unlink()


def claim_run_dir(
    path: str | os.PathLike[str], *, resume: bool = False, overwrite: bool = False
) -> _Claim:
    """Claim ``path`` for this process's writer; returns the claim (see :func:`release_with`).

    Args:
        path: the run directory (created if missing).

    Keyword Args:
        resume (bool): the writer continues the run in ``path`` (``--resume`` / ``load``), so
            a directory holding a run is expected. Default ``False``.
        overwrite (bool): replace a run already in ``path``: its run files are removed once
            the lock is held. Default ``False``: such a directory is refused.

    Raises:
        RunDirectoryLockedError: another process holds the directory's lock (checked first).
        RunDirectoryExistsError: ``path`` holds a run and neither ``resume`` nor ``overwrite``
            is set. Nothing in ``path`` is created or changed then.
    """
    path = Path(path)
    key = path.resolve()
    with _CLAIMS_LOCK:
        claim = _CLAIMS.get(key)
        if claim is None:
            if path.is_dir() and (path / LOCK_FILE).exists():
                probe = FileLock(str(path / LOCK_FILE))
                try:
                    probe.acquire(timeout=0)
                except Timeout:
                    raise RunDirectoryLockedError(
                        f"{path} is being written by {_holder(path)}: one writer per run "
                        "directory. Wait for it to finish (or stop it), then --resume it."
                    ) from None
                probe.release()
            if holds_run(path) and not (resume or overwrite):
                raise RunDirectoryExistsError(_refusal(path))
            path.mkdir(parents=True, exist_ok=True)
            claim = _Claim(path)
            try:
                claim.lock.acquire(timeout=0)
            except Timeout:  # another process took it between the probe and here
                raise RunDirectoryLockedError(
                    f"{path} is being written by {_holder(path)}: one writer per run "
                    "directory."
                ) from None
            info = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
            (path / WRITER_FILE).write_text(json.dumps(info))
            _CLAIMS[key] = claim
        elif holds_run(path) and not (resume or overwrite):
            raise RunDirectoryExistsError(_refusal(path))
        if overwrite and not resume:
            _clear(path)
        claim.users += 1
    return claim


def _drop(key: Path) -> bool:
    """One user of the claim on ``key`` is done; ``True`` when that released the lock."""
    with _CLAIMS_LOCK:
        claim = _CLAIMS.get(key)
        if claim is None:
            return False
        claim.users -= 1
        if claim.users > 0:
            return False
        del _CLAIMS[key]
        claim.lock.release(force=True)
        return True


def release(claim: _Claim, *, remove_dir: bool = False) -> None:
    """Give up one use of ``claim`` now (a writer that failed before it wrote anything).

    With ``remove_dir``, a directory left holding nothing but the guard's own files is removed
    once the lock is released: a run refused at construction leaves no directory behind.
    """
    path = claim.path
    if _drop(path.resolve()) and remove_dir:
        leftovers = {p.name for p in path.iterdir()} if path.is_dir() else set()
        if leftovers <= {LOCK_FILE, WRITER_FILE}:
            shutil.rmtree(path)


def release_with(owner: Any, claim: _Claim) -> None:
    """Release ``claim`` when ``owner`` (the agent) is garbage-collected or the process exits."""
    weakref.finalize(owner, _drop, claim.path.resolve())
