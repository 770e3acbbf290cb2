"""Plain data: the one conversion between Python/numpy/torch values and JSON-able containers.

Every file of a run holds *plain data*: dicts, lists (or tuples), ``str``, ``int``, ``float``,
``bool`` and ``None``, plus tensors in torch files. :func:`to_plain` turns a value into that
shape and :func:`from_plain` reads it back. What happens to a *leaf* (a value that is not a
list, tuple or mapping) is the one choice a caller makes, with ``leaves=``:

============  ===============================================================================
``"keep"``    leaves unchanged (a config's ``to_dict``: its fields are plain already)
``"json"``    lossy JSON for run-directory files: 0-d arrays / tensors / numpy scalars become
              Python numbers, non-finite floats ``None``, any other non-JSON leaf ``str(leaf)``
``"strict"``  only ``None``/``bool``/``int``/``float``/``str`` (and ``torch.dtype``, tagged as
              ``{"__torch_dtype__": "float32"}``); anything else raises ``TypeError`` naming
              where it sits (constructor arguments stored in a checkpoint)
``"python"``  numpy scalars become Python numbers (``random.getstate()``, numpy's state)
``"torch"``   numpy arrays become tensors, numpy scalars Python numbers: what
              ``torch.load(..., weights_only=True)`` accepts
============  ===============================================================================

Mappings become dicts with ``str(key)`` keys (``"torch"`` keeps the keys; ``"strict"`` refuses
non-``str`` keys). Tuples become lists (``sequences="keep"`` keeps each list or tuple's type).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Mapping
from typing import Any, Literal

import numpy as np

__all__ = ["DTYPE_TAG", "from_plain", "to_plain"]

#: The key of a tagged ``torch.dtype`` (``{"__torch_dtype__": "float32"}``).
DTYPE_TAG = "__torch_dtype__"

Leaves = Literal["keep", "json", "strict", "python", "torch"]
_LEAVES = ("keep", "json", "strict", "python", "torch")


def to_plain(
    value: Any,
    *,
    leaves: Leaves = "keep",
    sequences: Literal["list", "keep"] = "list",
    where: str = "value",
    why: str = "",
) -> Any:
    """``value`` as plain data: lists (or tuples), dicts and plain leaves, recursively.

    Args:
        value: any nesting of lists, tuples and mappings over leaves.

    Keyword Args:
        leaves (str): what happens to a leaf (the module's table): ``"keep"`` (default),
            ``"json"``, ``"strict"``, ``"python"`` or ``"torch"``.
        sequences (str): ``"list"`` (default: tuples become lists) or ``"keep"`` (a tuple
            stays a tuple, a list a list).
        where (str): ``"strict"`` only: the name of ``value`` in the error message; nested
            items extend it (``kwargs['sizes'][1]``).
        why (str): ``"strict"`` only: the error message's reason, after a colon.

    Returns:
        The converted copy (containers are always new; leaves may be the same objects).

    Raises:
        TypeError: with ``leaves="strict"``, for a leaf that is not plain data or a mapping
            with a non-``str`` key.

    Examples:
        >>> to_plain({"sizes": (200, 200), 3: [1.5]})
        {'sizes': [200, 200], '3': [1.5]}
        >>> to_plain({"ret": np.float32(2.5), "nll": float("nan"), "s": {1}}, leaves="json")
        {'ret': 2.5, 'nll': None, 's': '{1}'}
        >>> to_plain((3, (np.int64(7),), None), leaves="python")
        [3, [7], None]
        >>> to_plain({"x": np.zeros(2), "rows": (np.int64(1),)}, leaves="torch",
        ...          sequences="keep")
        {'x': tensor([0., 0.], dtype=torch.float64), 'rows': (1,)}
        >>> import torch
        >>> to_plain({"dtype": torch.float64, "sizes": (8,)}, leaves="strict")
        {'dtype': {'__torch_dtype__': 'float64'}, 'sizes': [8]}
        >>> to_plain({"act": torch.nn.ReLU}, leaves="strict", where="kwargs", why="refused")
        Traceback (most recent call last):
        ...
        TypeError: kwargs['act'] is a type, not plain data: refused
    """
    if leaves not in _LEAVES:
        raise ValueError(f"leaves must be one of {_LEAVES}, got {leaves!r}.")
    if sequences not in ("list", "keep"):
        raise ValueError(f"sequences must be 'list' or 'keep', got {sequences!r}.")
    return _to_plain(value, leaves, sequences, where, why)


def _to_plain(value: Any, leaves: str, sequences: str, where: str, why: str) -> Any:
    if leaves == "json":
        # 0-d numpy arrays / scalars and 0-d tensors (anything with .item() and ndim 0): a
        # type sniff of foreign values, not a contract
        if hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            return None
    elif leaves == "strict" and (value is None or isinstance(value, (bool, int, float, str))):
        return value
    if isinstance(value, (list, tuple)):
        strict = leaves == "strict"
        items = (
            _to_plain(v, leaves, sequences, f"{where}[{i}]" if strict else where, why)
            for i, v in enumerate(value)
        )
        return list(items) if sequences == "list" else type(value)(items)
    if isinstance(value, Mapping):
        if leaves == "torch":
            return {k: _to_plain(v, leaves, sequences, where, why) for k, v in value.items()}
        if leaves != "strict":
            return {str(k): _to_plain(v, leaves, sequences, where, why) for k, v in value.items()}
        if all(isinstance(k, str) for k in value):
            return {
                k: _to_plain(v, leaves, sequences, f"{where}[{k!r}]", why)
                for k, v in value.items()
            }
    return _leaf(value, leaves, where, why)


def _leaf(value: Any, leaves: str, where: str, why: str) -> Any:
    if leaves == "keep":
        return value
    if leaves == "json":
        if isinstance(value, (str, int, float, bool)) or value is None:
            return value
        return str(value)
    if leaves == "strict":
        torch = sys.modules.get("torch")  # a torch.dtype exists only once torch is imported
        if torch is not None and isinstance(value, torch.dtype):
            return {DTYPE_TAG: str(value).removeprefix("torch.")}
        reason = f": {why}" if why else ""
        raise TypeError(f"{where} is a {type(value).__name__}, not plain data{reason}")
    if leaves == "torch" and isinstance(value, np.ndarray):
        import torch

        return torch.from_numpy(np.ascontiguousarray(value))
    if isinstance(value, np.generic):  # "python" and "torch"
        return value.item()
    return value


def from_plain(value: Any, *, sequences: Literal["list", "tuple"] = "list") -> Any:
    """The inverse of :func:`to_plain`: tagged dtypes back to ``torch.dtype``, lists to tuples.

    Args:
        value: plain data (e.g. read back from JSON).

    Keyword Args:
        sequences (str): ``"list"`` (default: lists stay lists) or ``"tuple"`` (every list
            becomes a tuple, as ``random.setstate`` needs).

    Raises:
        ValueError: for a tagged dtype that torch does not have.

    Examples:
        >>> from_plain({"dtype": {"__torch_dtype__": "float64"}, "sizes": [8]})
        {'dtype': torch.float64, 'sizes': [8]}
        >>> from_plain([3, [1, 2], None], sequences="tuple")
        (3, (1, 2), None)
        >>> import random
        >>> state = random.getstate()
        >>> from_plain(to_plain(state, leaves="python"), sequences="tuple") == state
        True
    """
    if sequences not in ("list", "tuple"):
        raise ValueError(f"sequences must be 'list' or 'tuple', got {sequences!r}.")
    return _from_plain(value, sequences == "tuple")


def _from_plain(value: Any, tuples: bool) -> Any:
    if isinstance(value, dict):
        if set(value) == {DTYPE_TAG}:
            import torch

            dtype = getattr(torch, str(value[DTYPE_TAG]), None)
            if not isinstance(dtype, torch.dtype):
                raise ValueError(f"unknown torch dtype {value[DTYPE_TAG]!r}")
            return dtype
        return {k: _from_plain(v, tuples) for k, v in value.items()}
    if isinstance(value, list):
        items = [_from_plain(v, tuples) for v in value]
        return tuple(items) if tuples else items
    return value
