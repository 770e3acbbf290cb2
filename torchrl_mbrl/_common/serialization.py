"""Files that never destroy the last good copy and never run code on load.

Every file this project writes goes through :func:`atomic_write` (a temp file in the same
directory, flushed, fsynced and renamed over the target, so a failing write leaves the
previous copy intact). Agent files are written by :func:`save_checkpoint`, which tags them
with the algorithm (``kind``) and the package version, and read by :func:`load_checkpoint`,
which always uses ``torch.load(..., weights_only=True)``: a crafted file with a pickle payload
is refused instead of executed. Arrays must be stored as tensors, everything else as plain
containers (dict, list, tuple, str, int, float, bool, None).
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import os
import pickle
import tempfile
import zipfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

import torch

__all__ = [
    "CheckpointError",
    "ZipDiagnosis",
    "atomic_open",
    "atomic_write",
    "check_writable",
    "checkpoint_kind",
    "checkpoint_version",
    "diagnose_zip",
    "load_checkpoint",
    "save_checkpoint",
]

_FORMAT_KEY = "__torchrl_mbrl__"


def _package_version() -> str:
    try:
        from importlib.metadata import version

        return version("torchrl-mbrl")
    except Exception:  # pragma: no cover - not installed as a distribution
        return "unknown"


class CheckpointError(RuntimeError):
    """A file could not be loaded: truncated, corrupt, unsafe, or another algorithm's."""


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike[str], mode: str = "w", **kwargs: Any) -> Iterator[IO]:
    """Open a temp file beside ``path``; on a clean exit it is fsynced and renamed to ``path``.

    On any error the temp file is removed and ``path`` keeps its previous content.

    Args:
        path (str or Path): the final file.
        mode (str): ``"w"`` (text) or ``"wb"`` (binary).

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "a.txt"
        >>> with atomic_open(p) as f:
        ...     _ = f.write("hello")
        >>> p.read_text()
        'hello'
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open supports mode 'w' or 'wb', got {mode!r}")
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, mode, **kwargs) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write(path: str | os.PathLike[str], data: str | bytes) -> Path:
    """Write ``data`` (text or bytes) to ``path`` atomically (see :func:`atomic_open`)."""
    with atomic_open(path, "wb" if isinstance(data, bytes) else "w") as f:
        f.write(data)
    return Path(path)


def check_writable(directory: str | os.PathLike[str]) -> None:
    """Raise ``OSError`` naming ``directory`` unless a file can be created and removed in it."""
    directory = Path(directory)
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write_check.", dir=directory)
        os.close(fd)
        os.unlink(tmp)
    except OSError as err:
        raise OSError(
            err.errno, f"run directory {str(directory)!r} is not writable ({err.strerror})"
        ) from err


def save_checkpoint(state: dict[str, Any], path: str | os.PathLike[str], *, kind: str) -> Path:
    """Save ``state`` with ``torch.save``, atomically, tagged with ``kind`` and the version.

    ``state`` must hold only tensors and plain containers, so that :func:`load_checkpoint`
    can read it with ``weights_only=True``; this is checked before anything is written.

    Args:
        state (dict): the payload.
        path (str or Path): the file.

    Keyword Args:
        kind (str): what the file is (``"pets"``, ``"pilco"``, ``"dynamics_model"``, ...).
    """
    payload = dict(state)
    payload[_FORMAT_KEY] = {"kind": kind, "version": _package_version()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    try:  # refuse to write what could not be read back safely
        torch.load(io.BytesIO(buf.getvalue()), map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        raise TypeError(
            f"{kind} state holds an object that weights_only loading refuses; store arrays as "
            f"tensors and the rest as plain containers ({err})"
        ) from err
    return atomic_write(path, buf.getvalue())


def load_checkpoint(
    path: str | os.PathLike[str],
    *,
    kind: str,
    loader: str | None = None,
    map_location: str | torch.device = "cpu",
    required: Sequence[str] = (),
) -> dict[str, Any]:
    """Load a file written by :func:`save_checkpoint`, never unpickling arbitrary objects.

    Args:
        path (str or Path): the file.

    Keyword Args:
        kind (str): the kind expected; another kind raises :class:`CheckpointError` naming the
            right loader.
        loader (str, optional): how to name this loader in messages (e.g. ``"PETS.load"``).
        map_location: passed to ``torch.load``.
        required (sequence of str): top-level entries the caller needs; a file without one
            raises :class:`CheckpointError` naming the version that saved it.

    A file without the header but with a ``config["algo"]`` entry (written by ``save()``
    before the header existed, and loadable safely) is read as that algorithm's file.

    Raises:
        FileNotFoundError: no such file.
        CheckpointError: truncated/corrupt, unsafe (holds code), or another kind's file.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no such file: {str(path)!r}")
    size = path.stat().st_size
    _verify_zip(path, size)
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as err:
        raise CheckpointError(
            f"{str(path)!r} holds objects that safe loading refuses (it may run code): it was "
            "not written by this project's save() (or by an older save() that stored numpy "
            f"arrays: re-create it), or was tampered with ({_reason(err)})"
        ) from err
    except (RuntimeError, OSError, EOFError, zipfile.BadZipFile) as err:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt: {_diagnose(path, size)} "
            f"(torch.load: {str(err).splitlines()[0] if str(err) else type(err).__name__})"
        ) from err
    meta = state.get(_FORMAT_KEY) if isinstance(state, dict) else None
    if not isinstance(meta, dict):
        cfg = state.get("config") if isinstance(state, dict) else None
        if isinstance(cfg, dict) and isinstance(cfg.get("algo"), str):
            meta = {"kind": cfg["algo"], "version": "before 0.1.0 (no header)"}
        else:
            raise CheckpointError(
                f"{str(path)!r} is not a torchrl_mbrl checkpoint (no {_FORMAT_KEY!r} header)"
            )
    if meta.get("kind") != kind:
        hint = _LOADERS.get(str(meta.get("kind")), "its own loader")
        raise CheckpointError(
            f"{str(path)!r} is a {meta.get('kind')} file (saved by torchrl_mbrl "
            f"{meta.get('version')}), not a {kind} file: use {hint}"
            + (f" instead of {loader}" if loader else "")
        )
    missing = [k for k in required if k not in state]
    if missing:
        raise CheckpointError(
            f"{str(path)!r} is a {kind} file saved by torchrl_mbrl {meta.get('version')} "
            f"without {missing}; this is torchrl_mbrl {_package_version()}, which needs them: "
            "re-create the file with this version's save()"
        )
    return state


def checkpoint_version(state: dict[str, Any]) -> str | None:
    """The package version recorded in a state returned by :func:`load_checkpoint`."""
    meta = state.get(_FORMAT_KEY)
    return meta.get("version") if isinstance(meta, dict) else None


def _reason(err: Exception) -> str:
    # torch's weights_only message is a page long; its "WeightsUnpickler error" line says why.
    lines = [ln.strip() for ln in str(err).splitlines() if ln.strip()]
    for ln in lines:
        if "WeightsUnpickler error" in ln:
            return ln
    return lines[0] if lines else type(err).__name__


@dataclasses.dataclass(frozen=True)
class ZipDiagnosis:
    """What :func:`diagnose_zip` found in a file (torch files and SB3 agent zips are zips).

    Attributes:
        size (int): bytes on disk.
        layout (str): ``"agent"`` (SB3's ``data`` entry), ``"torch"`` (a ``torch.save``
            archive), ``"embedded"`` (only an archive inside the file was found: the outer zip
            lost its end, i.e. it was truncated), ``"other"`` (another zip) or ``"none"`` (not
            a readable zip).
        names (tuple of str): the entries (empty when not readable).
        stored_bytes (int): the entries' compressed sizes, summed.
        damaged (str or None): the first entry whose CRC does not match.
        open_error (Exception or None): why the file is not a readable zip.
        test_error (Exception or None): what reading the entries raised (a damaged header).
    """

    size: int
    layout: str
    names: tuple[str, ...] = ()
    stored_bytes: int = 0
    damaged: str | None = None
    open_error: Exception | None = None
    test_error: Exception | None = None

    @property
    def error(self) -> Exception | None:
        """The first error met: opening the zip, else reading its entries."""
        return self.open_error if self.open_error is not None else self.test_error


def diagnose_zip(path: str | os.PathLike[str]) -> ZipDiagnosis:
    """Read a zip file once: its layout, entries and the first damaged one (never raises for a
    bad file; callers turn the diagnosis into a message naming the fix).

    ``torch.load`` does not check the CRCs of tensor entries (a flipped byte would load as a
    silently wrong weight): this reads every entry.

    Args:
        path (str or Path): the file (must exist).

    Examples:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "t.pt"
        >>> torch.save({"w": torch.zeros(2)}, p)
        >>> d = diagnose_zip(p)
        >>> d.layout, d.damaged, d.error
        ('torch', None, None)
        >>> _ = p.write_bytes(p.read_bytes()[:100])
        >>> diagnose_zip(p).layout
        'none'
    """
    size = Path(path).stat().st_size
    try:
        archive = zipfile.ZipFile(path)
    except Exception as err:
        return ZipDiagnosis(size, "none", open_error=err)
    with archive:
        infos = archive.infolist()
        names = tuple(info.filename for info in infos)
        stored = sum(info.compress_size for info in infos)
        # ZipFile locates the last end-of-archive record; when the file was cut inside one of
        # its entries that are zips themselves, that is the inner archive's, which starts
        # mid-file
        if infos and min(info.header_offset for info in infos) > 0:
            layout = "embedded"
        elif "data" in names:
            layout = "agent"
        elif any(name.endswith("/data.pkl") for name in names):
            layout = "torch"
        else:
            layout = "other"
        try:
            damaged = archive.testzip()
        except Exception as err:
            return ZipDiagnosis(size, layout, names, stored, test_error=err)
    return ZipDiagnosis(size, layout, names, stored, damaged)


def _verify_zip(path: Path, size: int) -> None:
    # a torch file's CRCs, checked before torch.load (which does not check them)
    found = diagnose_zip(path)
    err = found.error
    if isinstance(err, (zipfile.BadZipFile, OSError, EOFError)):
        return  # not a zip (legacy or crafted pickle, cut short): torch.load reports it
    bad = f"? ({err})" if err is not None else found.damaged  # a damaged entry header
    if bad is not None:
        raise CheckpointError(
            f"{str(path)!r} is truncated or corrupt: zip entry {bad!r} is damaged (its CRC does "
            f"not match; {size} bytes on disk). Restore the file from a good copy."
        )


def _diagnose(path: Path, size: int) -> str:
    # torch files are zip archives: name what is missing or damaged in terms a user can act on.
    if size == 0:
        return "the file is empty (0 bytes)"
    found = diagnose_zip(path)
    if isinstance(found.error, zipfile.BadZipFile):
        return (
            f"{size} bytes on disk and no zip end record: the file was cut short (an "
            "interrupted copy or a full disk) or is not a torch file"
        )
    if found.error is not None:  # a damaged entry header fails inside zipfile itself
        return f"{size} bytes on disk, zip entries unreadable ({found.error})"
    if found.damaged is not None:
        return f"zip entry {found.damaged!r} is damaged ({size} bytes on disk)"
    if not any(n.endswith("data.pkl") for n in found.names):
        return f"zip entry 'data.pkl' is missing ({size} bytes on disk)"
    return f"{size} bytes on disk, entries hold {found.stored_bytes} bytes"


_LOADERS = {
    "pets": "PETS.load",
    "pilco": "PILCO.load",
    "dynamics_model": "DynamicsModel.load",
    "mbpo_dynamics": "MBPO.load_dynamics_model",
}


def checkpoint_kind(path: str | os.PathLike[str]) -> tuple[str, str] | None:
    """``(kind, loader)`` of a file written by :func:`save_checkpoint`, else ``None``.

    Reads the file with ``weights_only=True`` (never runs code); for other loaders' messages
    ("this is a PETS file, use PETS.load").
    """
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception:
        return None
    meta = state.get(_FORMAT_KEY) if isinstance(state, dict) else None
    if not isinstance(meta, dict) or not isinstance(meta.get("kind"), str):
        return None
    return meta["kind"], _LOADERS.get(meta["kind"], "its own loader")
