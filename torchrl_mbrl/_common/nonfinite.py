"""Finiteness checks at the boundary where real data enters a trainer.

Each trainer checks every real transition when it is collected, before anything learns from
it: :func:`check_transition` raises :class:`NonFiniteError` naming the env id, the step and the
field, or, with ``on_nonfinite="drop"``, returns ``False`` so the caller drops the transition
and counts it in its logs.
"""

from __future__ import annotations

from typing import Any, Literal

import numpy as np
import torch

__all__ = ["NonFiniteError", "OnNonFinite", "check_transition", "is_finite"]

OnNonFinite = Literal["raise", "drop"]


class NonFiniteError(ValueError):
    """A NaN or infinite value reached a place where it would be learned from or acted on."""


def is_finite(value: Any) -> bool:
    """Whether every entry of ``value`` (tensor, array, number, or a dict of those) is finite."""
    if isinstance(value, dict):
        return all(is_finite(v) for v in value.values())
    if isinstance(value, torch.Tensor):
        return bool(torch.isfinite(value).all()) if value.is_floating_point() else True
    arr = np.asarray(value)
    if arr.dtype.kind in "fc":
        return bool(np.isfinite(arr).all())
    return True


def check_transition(
    *, env_id: str, step: int, on_nonfinite: OnNonFinite = "raise", **fields: Any
) -> bool:
    """Check one real transition's fields (e.g. ``obs=..., action=..., reward=...``).

    Args:
        env_id (str): named in the error.
        step (int): the env step (counted by the trainer), named in the error.
        on_nonfinite (str): ``"raise"`` (default) or ``"drop"``.
        **fields: the values to check; dicts (Dict observations) are checked entry by entry.

    Returns:
        ``True`` when every field is finite; ``False`` when one is not and
        ``on_nonfinite="drop"``.

    Raises:
        NonFiniteError: a field is not finite and ``on_nonfinite="raise"``.

    Examples:
        >>> check_transition(env_id="Pendulum-v1", step=3, obs=[0.0, 1.0], reward=-1.0)
        True
        >>> check_transition(env_id="Pendulum-v1", step=3, reward=float("nan"),
        ...                  on_nonfinite="drop")
        False
    """
    if on_nonfinite not in ("raise", "drop"):
        raise ValueError(f"on_nonfinite must be 'raise' or 'drop', got {on_nonfinite!r}")
    for name, value in fields.items():
        if not is_finite(value):
            if on_nonfinite == "drop":
                return False
            raise NonFiniteError(
                f"{env_id}: non-finite {name} at env step {step} ({value!r}); nothing has "
                "learned from it. Fix the environment, or pass on_nonfinite='drop' to drop such "
                "transitions (they are counted in the logs)."
            )
    return True
