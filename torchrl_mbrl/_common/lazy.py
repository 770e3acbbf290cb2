"""Lazy package exports (PEP 562): a public name's module is imported on first access.

Keeps ``import sb3_mbrl`` and ``from torchrl_mbrl.models import DynamicsModel`` from importing
torchrl and tensordict (several seconds) when the caller never touches a TorchRL component.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["lazy_exports"]


def lazy_exports(
    package: str, exports: Mapping[str, str], namespace: dict[str, Any]
) -> tuple[Callable[[str], Any], Callable[[], list[str]]]:
    """A package's module-level ``__getattr__`` and ``__dir__`` for lazily imported names.

    Args:
        package (str): the package's ``__name__`` (used in the ``AttributeError`` message).
        exports (Mapping[str, str]): public name -> the module that defines it.
        namespace (dict): the package's ``globals()``; a resolved name is cached there, so
            ``__getattr__`` runs once per name.

    Returns:
        ``(__getattr__, __dir__)``, to assign at the package's top level.

    Examples:
        >>> getattr_, dir_ = lazy_exports("pkg", {"sqrt": "math"}, {})
        >>> getattr_("sqrt")(9.0)
        3.0
        >>> "sqrt" in dir_()
        True
        >>> getattr_("cbrt")
        Traceback (most recent call last):
        ...
        AttributeError: module 'pkg' has no attribute 'cbrt'
    """

    def __getattr__(name: str) -> Any:
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        namespace[name] = value
        return value

    def __dir__() -> list[str]:
        return sorted({*namespace, *exports})

    return __getattr__, __dir__
