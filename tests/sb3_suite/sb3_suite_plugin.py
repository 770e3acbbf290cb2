"""pytest plugin: run stable-baselines3's own test suite with ``MBPO`` bound in place of ``SAC``.

Loaded with ``-p sb3_suite_plugin`` by ``tests/sb3_suite/run.sh`` inside an unpacked
stable-baselines3 sdist (its ``tests/`` folder is not part of this repository).

``SB3_SUITE_ALGO=MBPO`` (default) rebinds ``stable_baselines3.SAC`` and
``stable_baselines3.sac.SAC`` to :class:`sb3_mbrl.MBPO` before SB3's test modules import it,
so ``from stable_baselines3 import SAC`` in those modules yields MBPO, constructed with no extra
arguments. ``SB3_SUITE_ALGO=SAC`` leaves SAC in place (the baseline run).

Only the tests that exercise SAC are kept: a parametrised test whose parameters hold the SAC
class (also inside tuples/dicts) or the name ``"sac"``; an unparametrised-over-algorithms test
whose body names ``SAC``. Test ids are the same in both modes, so the two runs compare line by
line.
"""

from __future__ import annotations

import os
import types
from typing import Any

import pytest

ALGO = os.environ.get("SB3_SUITE_ALGO", "MBPO").upper()


def pytest_configure(config: pytest.Config) -> None:
    if ALGO not in ("MBPO", "SAC"):
        raise pytest.UsageError(f"SB3_SUITE_ALGO must be MBPO or SAC, got {ALGO!r}.")
    if ALGO == "MBPO":
        import stable_baselines3
        import stable_baselines3.sac

        from sb3_mbrl import MBPO

        stable_baselines3.SAC = MBPO  # type: ignore[misc]
        stable_baselines3.sac.SAC = MBPO  # type: ignore[attr-defined,misc]


def _bound_sac() -> type:
    import stable_baselines3

    return stable_baselines3.SAC


def _holds_sac(value: Any, sac: type) -> bool:
    if value is sac:
        return True
    if isinstance(value, str):
        return value.lower() == "sac"
    if isinstance(value, (tuple, list)):
        return any(_holds_sac(v, sac) for v in value)
    if isinstance(value, dict):
        return any(_holds_sac(v, sac) for v in value.values())
    return False


def _is_algorithm(value: Any) -> bool:
    from stable_baselines3.common.base_class import BaseAlgorithm

    if isinstance(value, type) and issubclass(value, BaseAlgorithm):
        return True
    if isinstance(value, (tuple, list)):
        return any(_is_algorithm(v) for v in value)
    return False


def _names(code: types.CodeType) -> set[str]:
    names = set(code.co_names)
    for const in code.co_consts:
        if isinstance(const, types.CodeType):
            names |= _names(const)
    return names


def _exercises_sac(item: pytest.Item, sac: type) -> bool:
    params = getattr(getattr(item, "callspec", None), "params", {})
    if any(_holds_sac(v, sac) for v in params.values()):
        return True
    if any(_is_algorithm(v) or str(v).lower() in _ALGO_NAMES for v in params.values()):
        return False  # parametrised over algorithms, and this case is another one
    fn = getattr(item, "function", None)
    code = getattr(fn, "__code__", None)
    return code is not None and "SAC" in _names(code)


_ALGO_NAMES = {"a2c", "ppo", "dqn", "ddpg", "td3", "sac"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    sac = _bound_sac()
    kept = [item for item in items if _exercises_sac(item, sac)]
    deselected = [item for item in items if not _exercises_sac(item, sac)]
    if deselected:
        config.hook.pytest_deselected(items=deselected)
    items[:] = kept


def pytest_report_header(config: pytest.Config) -> str:
    sac = _bound_sac()
    return f"sb3_suite_plugin: SAC bound to {sac.__module__}.{sac.__qualname__}"
