"""Run directories shared by PETS, PILCO and MBPO: CSV/JSON rows, learning-curve PNG, progress."""

from __future__ import annotations

import argparse
import csv
import io
import json
import os
import time
import warnings
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from tqdm.auto import tqdm

from torchrl_mbrl._common.plain import to_plain
from torchrl_mbrl._common.serialization import atomic_open, atomic_write, check_writable
from torchrl_mbrl.runs.agent import Agent, require_agent
from torchrl_mbrl.runs.guard import (
    RunDirectoryExistsError,
    RunDirectoryLockedError,
    claim_run_dir,
    next_free_run_dir,
    release,
    release_with,
)

__all__ = [
    "RunDirMixin",
    "RunLogger",
    "default_run_dir",
    "plot_learning_curve",
    "save_figure",
    "train_cli",
]


class RunLogger:
    """Writes one row per episode/trial/evaluation to ``progress.csv`` and ``progress.json``.

    A run directory holds ``config.json`` (what the run was asked to do), ``progress.csv``
    and ``progress.json`` (one row per :meth:`log`, rewritten each time so a crashed run
    keeps what it had) and ``learning_curve.png`` (redrawn by :meth:`plot`). Every file is
    written atomically (a temp file renamed over the old one), so a failing write (full disk,
    a run dir gone read-only) raises and leaves the previous copy intact; :meth:`check` tells
    a trainer early that the directory stopped accepting files.

    Args:
        out_dir (str or Path): the run directory; created if missing.

    Keyword Args:
        config (Mapping, optional): written to ``config.json``.
        x_key (str): the row key on the learning curve's x axis (default ``"env_steps"``).
        y_key (str): the row key on its y axis (default ``"return"``).
        title (str): the plot's title.
        rows (sequence of dict, optional): rows of a resumed run (from its checkpoint): the
            files are rewritten with exactly these at once, so rows a crash logged after the
            checkpoint are dropped rather than duplicated, and ``wall_time_s`` continues from
            the last row's.

    Examples:
        >>> import tempfile
        >>> log = RunLogger(tempfile.mkdtemp(), config={"algo": "pets"})
        >>> log.log({"episode": 0, "env_steps": 200, "return": -1200.0})
        >>> log.plot().name
        'learning_curve.png'
        >>> sorted(p.name for p in log.out_dir.iterdir())
        ['config.json', 'learning_curve.png', 'progress.csv', 'progress.json']
    """

    def __init__(
        self,
        out_dir: str | os.PathLike[str],
        *,
        config: Mapping[str, Any] | None = None,
        x_key: str = "env_steps",
        y_key: str = "return",
        title: str = "",
        rows: Sequence[Mapping[str, Any]] | None = None,
    ) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        check_writable(self.out_dir)
        self.rows: list[dict[str, Any]] = []
        self.x_key, self.y_key, self.title = x_key, y_key, title
        self._start = time.perf_counter()
        if config is not None:
            text = json.dumps(to_plain(config, leaves="json"), indent=2)
            atomic_write(self.out_dir / "config.json", text)
        if rows is not None:
            self.rows = [dict(r) for r in rows]
            if self.rows and isinstance(self.rows[-1].get("wall_time_s"), (int, float)):
                self._start -= float(self.rows[-1]["wall_time_s"])
            self._write_rows()

    def check(self) -> None:
        """Raise ``OSError`` naming the run dir unless a file can be created in it."""
        check_writable(self.out_dir)

    def write_json(self, name: str, value: Any) -> Path:
        """Write ``value`` as ``name`` (e.g. ``"summary.json"``) in the run dir, atomically."""
        text = json.dumps(to_plain(value, leaves="json"), indent=2)
        return atomic_write(self.out_dir / name, text)

    @property
    def csv_path(self) -> Path:
        return self.out_dir / "progress.csv"

    @property
    def json_path(self) -> Path:
        return self.out_dir / "progress.json"

    @property
    def png_path(self) -> Path:
        return self.out_dir / "learning_curve.png"

    def log(self, row: Mapping[str, Any]) -> None:
        """Append ``row`` (adds ``wall_time_s``) and rewrite the CSV and JSON files."""
        row = {k: to_plain(v, leaves="json") for k, v in row.items()}
        row.setdefault("wall_time_s", round(time.perf_counter() - self._start, 3))
        self.rows.append(row)
        self._write_rows()

    def _write_rows(self) -> None:
        keys: list[str] = []
        for r in self.rows:
            keys += [k for k in r if k not in keys]
        with atomic_open(self.csv_path, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=keys)
            writer.writeheader()
            for r in self.rows:
                writer.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in keys})
        atomic_write(self.json_path, json.dumps(self.rows, indent=2))

    def plot(self, **kwargs: Any) -> Path:
        """Redraw ``learning_curve.png`` from the rows logged so far."""
        return plot_learning_curve(
            self.rows, self.png_path, x_key=self.x_key, y_key=self.y_key, title=self.title,
            **kwargs,
        )

    def progress(self, iterable: Iterable[Any] | None = None, **kwargs: Any) -> tqdm:
        """A tqdm progress bar (disabled with ``disable=True``)."""
        return tqdm(iterable, dynamic_ncols=True, **kwargs)


def plot_learning_curve(
    rows: Sequence[Mapping[str, Any]],
    path: str | os.PathLike[str],
    *,
    x_key: str = "env_steps",
    y_key: str = "return",
    title: str = "",
    band: tuple[str, str] | None = None,
    extra: Sequence[str] = (),
) -> Path:
    """Plot ``y_key`` against ``x_key`` (plus optional ``band=(low_key, high_key)`` shading and
    ``extra`` series) and save it to ``path`` as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = Path(path)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    pts = [r for r in rows if r.get(x_key) is not None and r.get(y_key) is not None]
    xs = [r[x_key] for r in pts]
    ax.plot(xs, [r[y_key] for r in pts], marker="o", label=y_key)
    for key in extra:
        sel = [r for r in rows if r.get(key) is not None and r.get(x_key) is not None]
        ax.plot([r[x_key] for r in sel], [r[key] for r in sel], marker=".", label=key)
    if band is not None:
        sel = [r for r in rows if r.get(band[0]) is not None and r.get(band[1]) is not None]
        ax.fill_between(
            [r[x_key] for r in sel], [r[band[0]] for r in sel], [r[band[1]] for r in sel],
            alpha=0.25, label=f"{band[0]}..{band[1]}",
        )
    ax.set_xlabel(x_key)
    ax.set_ylabel(y_key)
    if title:
        ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    return save_figure(fig, path)


def save_figure(fig: Any, path: str | os.PathLike[str]) -> Path:
    """Write a matplotlib figure to ``path`` as a PNG, atomically, and close it."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    return atomic_write(Path(path), buf.getvalue())


class RunDirMixin:
    """The run-directory half of the one API that PETS, PILCO and MBPO share.

    An agent built with ``out_dir`` writes ``config.json`` (its config's dict), one row per
    episode / trial / epoch to ``progress.csv`` and ``progress.json``, ``learning_curve.png``,
    ``summary.json`` and its checkpoint ``agent.<ext>`` (:attr:`checkpoint_name`), all
    atomically. :meth:`write_checkpoint` saves the agent and the summary together, so the
    rows in the checkpoint and in the files agree; an agent loaded from the run directory
    continues both (:meth:`_open_run_dir` with the checkpoint's rows).

    Subclasses set the class attributes and implement ``save(path)``, :attr:`budget_done` and
    call :meth:`_open_run_dir` / :meth:`_log_row`.

    Class attributes:
        algo_name (str): ``"pets"``, ``"pilco"`` or ``"mbpo"``.
        checkpoint_name (str): the checkpoint's file name in the run directory.
        budget_unit (str): what ``learn(n)`` counts (``"episodes"``, ``"trials"``, ``"steps"``).
    """

    algo_name: ClassVar[str] = ""
    checkpoint_name: ClassVar[str] = "agent.pt"
    budget_unit: ClassVar[str] = ""
    # the attribute holding the RunLogger ("run_logger" where a host class owns `logger`, as
    # SB3's algorithms do)
    run_logger_attr: ClassVar[str] = "logger"

    out_dir: Path | None
    logger: RunLogger | None
    history: list[dict[str, Any]]

    def _open_run_dir(
        self,
        out_dir: str | os.PathLike[str] | None,
        config: Mapping[str, Any],
        *,
        title: str,
        x_key: str = "env_steps",
        y_key: str = "return",
        rows: Sequence[Mapping[str, Any]] | None = None,
        overwrite: bool = False,
    ) -> None:
        """Set :attr:`out_dir`, :attr:`logger` and :attr:`history` (``rows`` when resuming).

        The directory is claimed first (:func:`~torchrl_mbrl.runs.guard.claim_run_dir`): a
        fresh run (``rows is None``) into a directory that holds a run is refused unless
        ``overwrite``, and a directory another process writes is refused either way.
        """
        self.out_dir = None if out_dir is None else Path(out_dir)
        logger = None
        self.history = [dict(r) for r in rows or ()]
        if self.out_dir is not None:
            claim = claim_run_dir(self.out_dir, resume=rows is not None, overwrite=overwrite)
            release_with(self, claim)
            logger = RunLogger(
                self.out_dir, config=config, x_key=x_key, y_key=y_key, title=title,
                rows=self.history,
            )
            self.history = logger.rows
        setattr(self, self.run_logger_attr, logger)

    def _log_row(self, row: Mapping[str, Any], **plot_kwargs: Any) -> dict[str, Any]:
        """Append ``row`` to :attr:`history` (and the run directory's files); returns it."""
        row = {k: v for k, v in row.items() if v is not None}
        logger = getattr(self, self.run_logger_attr)
        if logger is not None:
            logger.log(row)
            logger.plot(**plot_kwargs)
            return self.history[-1]
        row = {k: to_plain(v, leaves="json") for k, v in row.items()}
        self.history.append(row)
        return row

    @property
    def rows(self) -> list[dict[str, Any]]:
        """Deprecated alias of :attr:`history` (removed in the next release)."""
        name = type(self).__name__
        warnings.warn(f"{name}.rows is deprecated; use {name}.history.", DeprecationWarning,
                      stacklevel=2)
        return self.history

    @property
    def budget_done(self) -> int:
        """How much of a ``learn`` budget has run (episodes / trials / env steps)."""
        raise NotImplementedError

    @property
    def checkpoint_path(self) -> Path | None:
        """``out_dir / checkpoint_name`` (``None`` without a run directory)."""
        return None if self.out_dir is None else self.out_dir / self.checkpoint_name

    @classmethod
    def checkpoint_file(cls, path: str | os.PathLike[str]) -> Path:
        """``path`` itself, or the checkpoint inside it when ``path`` is a run directory."""
        path = Path(path)
        if path.is_dir():
            file = path / cls.checkpoint_name
            if not file.exists():
                raise FileNotFoundError(
                    f"{path} is a directory without {cls.checkpoint_name}: not a {cls.algo_name} "
                    "run directory, or its run crashed before the first checkpoint."
                )
            return file
        return path

    def summary(self) -> dict[str, Any]:
        """The run's headline numbers (``summary.json``)."""
        returns = [r["return"] for r in self.history if isinstance(r.get("return"), (int, float))]
        last = self.history[-1] if self.history else {}
        return {
            "algo": self.algo_name,
            "env_id": getattr(self, "env_id", None),
            "seed": getattr(self, "seed", None),
            self.budget_unit or "budget_done": self.budget_done,
            "env_steps": last.get("env_steps"),
            "rows": len(self.history),
            "final_return": returns[-1] if returns else None,
            "best_return": max(returns) if returns else None,
            "wall_time_s": last.get("wall_time_s"),
        }

    def write_checkpoint(self) -> Path | None:
        """Save the agent to :attr:`checkpoint_path` and write ``summary.json`` (no-op without
        a run directory); returns the checkpoint's path."""
        logger = getattr(self, self.run_logger_attr)
        if self.out_dir is None or logger is None:
            return None
        path = self._save_checkpoint(self.checkpoint_path)
        logger.write_json("summary.json", self.summary())
        return Path(path) if path is not None else self.checkpoint_path

    def _save_checkpoint(self, path: Path) -> Any:
        """Write the checkpoint file (``save(path)``; MBPO adds its resume state)."""
        return self.save(path)  # type: ignore[attr-defined]


def default_run_dir(algo: str, env_id: str, seed: int | None) -> Path:
    """``runs/<algo>/<env id with / as _>-s<seed>``: every ``mbrl train`` run's default."""
    return Path("runs") / algo / f"{env_id.replace('/', '_')}-s{seed}"


def train_cli(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    config_cls: Any,
    default_env: str,
    budget_field: str,
    build: Callable[[argparse.Namespace, Any, Path], Agent],
    resume: Callable[[argparse.Namespace, Path], Agent],
    learn: Callable[[Agent, int], Agent] | None = None,
    extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    report: Callable[[Agent], None] | None = None,
) -> int:
    """The ``mbrl train ALGO`` driver shared by the three algorithms; returns the exit code.

    Shared flags: ``--env --seed --out --device --threads --resume``; every other flag comes
    from ``config_cls``'s fields (:meth:`Config.add_arguments`, ``--progress/--no-progress``
    and the budget field included). A fresh run builds ``config_cls.for_env(env)`` with the
    flags set applied, then ``build(args, config, out_dir)``; ``--resume RUN_DIR`` calls
    ``resume(args, run_dir)`` and learns what is left of the budget (the saved config's, or
    the budget flag's), so a resumed run ends where an uninterrupted one would.

    Args:
        argv: the arguments after ``mbrl train ALGO``.

    Keyword Args:
        prog (str): the parser's program name.
        description (str): the parser's description.
        config_cls: the algorithm's :class:`~torchrl_mbrl._common.config.Config` subclass.
        default_env (str): ``--env``'s default.
        budget_field (str): the config field ``learn(n)`` counts (e.g. ``"episodes"``).
        build: ``(args, config, out_dir) -> agent`` writing to ``out_dir`` (an
            :class:`~torchrl_mbrl.runs.agent.Agent`; anything else raises ``TypeError``).
        resume: ``(args, run_dir) -> agent`` loaded from the run directory's checkpoint.
        learn: ``(agent, n) -> agent`` (default ``agent.learn(n)``).
        extra_arguments: adds algorithm-only flags to the parser.
        report: prints the rows of the finished run.
    """
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--env", default=None, help=f"env id (default {default_env})")
    p.add_argument("--seed", type=int, default=None, help="the run's seed (default 0)")
    p.add_argument("--out", default=None, help="run directory (default runs/<algo>/<env>-s<seed>)")
    p.add_argument("--device", default=None, help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=1,
                   help="torch.set_num_threads (0 keeps torch's default; 1 reproduces the "
                        "recorded runs)")
    p.add_argument("--resume", default=None, metavar="RUN_DIR",
                   help="continue the run in RUN_DIR from its last checkpoint")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run already in --out (default: such a directory is refused)")
    if extra_arguments is not None:
        extra_arguments(p)
    config_cls.add_arguments(p)
    args = p.parse_args(list(argv) if argv is not None else [])
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    overrides = config_cls.overrides_from_args(args)
    if args.resume is not None:
        others = sorted(k for k in overrides if k not in (budget_field, "progress"))
        given = [f for f in ("env", "seed", "out") if getattr(args, f) is not None]
        given += ["overwrite"] if args.overwrite else []
        if others or given:
            p.error(
                "--resume continues the run with its saved config; drop "
                + ", ".join(["--" + k.replace("_", "-") for k in given + others])
            )
        run_dir = Path(args.resume)
        try:
            agent = require_agent(resume(args, run_dir), "resume")
        except RunDirectoryLockedError as err:
            p.exit(2, f"{prog}: error: {err}\n")
        total = overrides.get(budget_field, getattr(agent.config, budget_field))
        out = run_dir
    else:
        env = args.env or default_env
        args.env = env
        args.seed = 0 if args.seed is None else args.seed
        config = config_cls.for_env(env).replace(**overrides)
        if args.out:
            out = Path(args.out)
        else:  # repeated runs never collide: runs/<algo>/<env>-s<seed>, then _1, _2, ...
            out = next_free_run_dir(default_run_dir(config_cls.algo, env, args.seed))
            print(f"run directory: {out}")
        # refuse (or clear, with --overwrite) before anything is built; the agent then writes
        # under this process's claim
        created = not out.exists()
        try:
            claim = claim_run_dir(out, overwrite=args.overwrite)
        except (RunDirectoryExistsError, RunDirectoryLockedError) as err:
            p.exit(2, f"{prog}: error: {err}\n")
        try:
            agent = require_agent(build(args, config, out), "build")
        except BaseException:  # refused at construction: a directory made for it goes again
            release(claim, remove_dir=created)
            raise
        release_with(agent, claim)
        total = getattr(config, budget_field)
    left = int(total) - int(agent.budget_done)
    if left > 0:
        agent = (learn or (lambda a, n: a.learn(n)))(agent, left)
    else:
        print(f"{out}: the run already has {agent.budget_done} of {total} {budget_field}.")
    agent.write_checkpoint()
    if report is not None:
        report(agent)
    print(f"run directory: {out}")
    return 0
