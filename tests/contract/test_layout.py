"""The layout's rules, read from the source (AST): module sizes and no cross-module private names.

- no module of ``torchrl_mbrl`` or ``sb3_mbrl`` over 700 lines; MBPO's algorithm file
  (``sb3_mbrl/mbpo/mbpo.py``) at most 600;
- no private name (``_x``) taken from another module of the two packages, neither imported
  (``from X import _x``) nor read as a module attribute (``X._x``, ``import X as m; m._x``).
  Public names of the private shared modules (``torchrl_mbrl._common.*``) are fine; a module
  may import its own names.

- no module of the two packages imports one of the old module paths kept as aliases for
  users (``torchrl_mbrl.config``, ``torchrl_mbrl.lenses``, ...): in-package code imports the
  module that defines a name.

Each check reports every offender in one message.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("torchrl_mbrl", "sb3_mbrl")
MAX_LINES = 700
MAX_MBPO_LINES = 600
MBPO_ALGORITHM = ROOT / "sb3_mbrl" / "mbpo" / "mbpo.py"

#: old module paths that stay importable for users as thin re-exporting aliases
ALIASES = {
    "torchrl_mbrl.config", "torchrl_mbrl.io", "torchrl_mbrl.checks", "torchrl_mbrl._lazy",
    "torchrl_mbrl.experiment", "torchrl_mbrl.lenses", "torchrl_mbrl.lens_report",
    "torchrl_mbrl.value", "sb3_mbrl.value",
}


def _modules() -> Iterator[Path]:
    for package in PACKAGES:
        yield from sorted((ROOT / package).rglob("*.py"))


def _rel(path: Path) -> str:
    return path.relative_to(ROOT).as_posix()


def _dotted(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _is_ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def _is_module(name: str) -> bool:
    base = ROOT.joinpath(*name.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _absolute(node: ast.ImportFrom, here: str, is_package: bool) -> str:
    if not node.level:
        return node.module or ""
    base = here.split(".")
    base = base[: len(base) - node.level + (1 if is_package else 0)]
    return ".".join([*base, *([node.module] if node.module else [])])


def _attribute_chain(node: ast.AST) -> list[str] | None:
    names: list[str] = []
    while isinstance(node, ast.Attribute):
        names.append(node.attr)
        node = node.value
    if not isinstance(node, ast.Name):
        return None
    names.append(node.id)
    return names[::-1]


def private_uses(path: Path, source: str | None = None) -> list[str]:
    """``file:line: what`` for each private name ``path`` (its text, or ``source``) takes from
    another module of ours."""
    here = _dotted(path)
    tree = ast.parse(path.read_text() if source is None else source, str(path))
    own = {here}
    out: list[str] = []
    aliases: dict[str, str] = {}  # local name -> our module it is bound to
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if _is_ours(alias.name):
                    if alias.asname:
                        aliases[alias.asname] = alias.name
                    if any(_private(p) for p in alias.name.split(".")[1:]) and not (
                        alias.name.startswith("torchrl_mbrl._common")
                    ):
                        out.append(f"{_rel(path)}:{node.lineno}: import {alias.name}")
        elif isinstance(node, ast.ImportFrom):
            source = _absolute(node, here, path.name == "__init__.py")
            if not _is_ours(source):
                continue
            for alias in node.names:
                target = f"{source}.{alias.name}"
                if _is_module(target):
                    aliases[alias.asname or alias.name] = target
                if source in own or not _private(alias.name):
                    continue
                if _is_module(target) and target.startswith("torchrl_mbrl._common"):
                    continue
                out.append(f"{_rel(path)}:{node.lineno}: from {source} import {alias.name}")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute) or not _private(node.attr):
            continue
        chain = _attribute_chain(node.value)
        if chain is None:
            continue
        head = aliases.get(chain[0], chain[0])
        module = ".".join([head, *chain[1:]])
        if _is_ours(module) and _is_module(module) and module not in own:
            out.append(f"{_rel(path)}:{node.lineno}: {module}.{node.attr}")
    return sorted(set(out), key=lambda s: (s.split(":")[0], int(s.split(":")[1])))


def long_modules() -> list[str]:
    out = []
    for path in _modules():
        n = len(path.read_text().splitlines())
        if n > MAX_LINES:
            out.append(f"{_rel(path)} ({n} lines)")
    return out


def private_offenders() -> list[str]:
    return [use for path in _modules() for use in private_uses(path)]


def _files(offenders: list[str]) -> set[str]:
    return {o.split(" ")[0].split(":")[0] for o in offenders}


# --- sizes ------------------------------------------------------------------------------------
def test_no_module_over_700_lines() -> None:
    offenders = long_modules()
    assert not offenders, f"modules over {MAX_LINES} lines: " + "; ".join(offenders)


def test_mbpo_algorithm_file_is_sac_sized() -> None:
    if not MBPO_ALGORITHM.is_file():
        pytest.skip("sb3_mbrl/mbpo/mbpo.py does not exist yet")
    n = len(MBPO_ALGORITHM.read_text().splitlines())
    assert n <= MAX_MBPO_LINES, f"{_rel(MBPO_ALGORITHM)} has {n} lines (> {MAX_MBPO_LINES})"


# --- private names ----------------------------------------------------------------------------
def test_no_private_name_from_another_module() -> None:
    offenders = private_offenders()
    assert not offenders, "private names taken from another module:\n" + "\n".join(offenders)


# --- aliases ----------------------------------------------------------------------------------
def alias_imports(path: Path) -> list[str]:
    """``file:line: module`` for each import of an alias module by ``path``."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        names = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            names = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
        out += [f"{_rel(path)}:{node.lineno}: {n}" for n in names if n in ALIASES]
    return out


def test_package_code_does_not_import_the_alias_modules() -> None:
    offenders = [
        use for path in _modules() if _dotted(path) not in ALIASES for use in alias_imports(path)
    ]
    assert not offenders, "in-package imports of alias modules:\n" + "\n".join(offenders)


def test_every_alias_module_is_a_thin_re_export() -> None:
    for name in sorted(ALIASES):
        path = ROOT.joinpath(*name.split(".")).with_suffix(".py")
        assert len(path.read_text().splitlines()) <= 12, f"{name} holds code: move it"


# --- the checker itself -------------------------------------------------------------------------
def _uses(source: str) -> list[str]:
    # checked as if it were torchrl_mbrl/probe.py, against the real package files
    uses = private_uses(ROOT / "torchrl_mbrl" / "probe.py", source)
    return [u.split(": ", 1)[1] for u in uses]


def test_checker_finds_each_kind_of_private_use() -> None:
    source = "\n".join([
        "from torchrl_mbrl.envs.tasks import _REGISTRY, Task",
        "from torchrl_mbrl.envs import tasks as t",
        "import torchrl_mbrl.envs.tasks",
        "import torchrl_mbrl.envs.tasks as tasks_module",
        "from torchrl_mbrl._common.config import Config, _convert",
        "from torchrl_mbrl._common import config",
        "from torchrl_mbrl import __version__",
        "t._load_builtin_tasks()",
        "torchrl_mbrl.envs.tasks._REGISTRY",
        "tasks_module._BUILTINS_LOADED",
        "config.Config, t.__name__, Task._private_method",
        "",
    ])
    assert _uses(source) == [
        "from torchrl_mbrl.envs.tasks import _REGISTRY",
        "from torchrl_mbrl._common.config import _convert",
        "torchrl_mbrl.envs.tasks._load_builtin_tasks",
        "torchrl_mbrl.envs.tasks._REGISTRY",
        "torchrl_mbrl.envs.tasks._BUILTINS_LOADED",
    ]


def test_checker_allows_own_names_and_public_common_names() -> None:
    source = "\n".join([
        "from torchrl_mbrl.probe import _helper",
        "from torchrl_mbrl._common.plain import to_plain",
        "from torchrl_mbrl._common import lazy",
        "import torchrl_mbrl._common.serialization as ser",
        "ser.atomic_write, lazy.lazy_exports",
        "",
    ])
    assert _uses(source) == []
