"""Run directories shared by PETS, PILCO and MBPO: CSV/JSON rows, learning-curve PNG, progress."""

from __future__ import annotations

import csv
import io
import json
import math
import os
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from torchrl_mbrl.io import atomic_open, atomic_write, check_writable

__all__ = ["RunLogger", "plot_learning_curve"]


def _jsonable(value: Any) -> Any:
    if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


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

    Examples:
        >>> import tempfile
        >>> log = RunLogger(tempfile.mkdtemp(), config={"algo": "pets"})
        >>> log.log({"episode": 0, "env_steps": 200, "return": -1200.0})
        >>> log.plot()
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
    ) -> None:
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        check_writable(self.out_dir)
        self.rows: list[dict[str, Any]] = []
        self.x_key, self.y_key, self.title = x_key, y_key, title
        self._start = time.perf_counter()
        if config is not None:
            atomic_write(self.out_dir / "config.json", json.dumps(_jsonable(config), indent=2))

    def check(self) -> None:
        """Raise ``OSError`` naming the run dir unless a file can be created in it."""
        check_writable(self.out_dir)

    def write_json(self, name: str, value: Any) -> Path:
        """Write ``value`` as ``name`` (e.g. ``"summary.json"``) in the run dir, atomically."""
        return atomic_write(self.out_dir / name, json.dumps(_jsonable(value), indent=2))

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
        row = {k: _jsonable(v) for k, v in row.items()}
        row.setdefault("wall_time_s", round(time.perf_counter() - self._start, 3))
        self.rows.append(row)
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
    buf = io.BytesIO()
    try:
        fig.savefig(buf, format="png")
    finally:
        plt.close(fig)
    return atomic_write(path, buf.getvalue())
