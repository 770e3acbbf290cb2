"""Import hygiene: MBPO and the world models do not import torchrl; every public name resolves."""

from __future__ import annotations

import importlib
import json
import subprocess
import sys

import pytest

PACKAGES = [
    "torchrl_mbrl",
    "torchrl_mbrl.runs",
    "torchrl_mbrl.envs",
    "torchrl_mbrl.models",
    "torchrl_mbrl.planners",
    "torchrl_mbrl.pilco",
    "sb3_mbrl",
]


def _loaded_after(statement: str) -> dict[str, bool]:
    """Which heavy packages a fresh interpreter has in ``sys.modules`` after ``statement``."""
    probe = (
        f"{statement}\nimport json, sys, gymnasium\n"
        "loaded = {m: m in sys.modules for m in ('torchrl', 'tensordict')}\n"
        "loaded['swingup'] = 'mbrl/CartPoleSwingUp-v0' in gymnasium.registry\n"
        "print(json.dumps(loaded))"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, check=True, timeout=120
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.mark.parametrize(
    "statement",
    [
        "import sb3_mbrl",
        "from torchrl_mbrl.models import DynamicsModel",
        "from torchrl_mbrl.envs import make_env, get_task",
    ],
)
def test_light_imports_leave_torchrl_and_tensordict_out(statement: str) -> None:
    # any import of the package registers the swing-up task, torchrl or not
    assert _loaded_after(statement) == {"torchrl": False, "tensordict": False, "swingup": True}


@pytest.mark.parametrize("package", PACKAGES)
def test_every_public_name_resolves(package: str) -> None:
    module = importlib.import_module(package)
    assert module.__all__, package
    missing = [name for name in module.__all__ if getattr(module, name, None) is None]
    assert not missing, f"{package}.__all__ names that do not resolve: {missing}"
    assert set(module.__all__) <= set(dir(module))


@pytest.mark.parametrize("package", PACKAGES)
def test_star_import(package: str) -> None:
    namespace: dict[str, object] = {}
    exec(f"from {package} import *", namespace)
    module = importlib.import_module(package)
    assert set(module.__all__) <= set(namespace)


@pytest.mark.parametrize("package", ["torchrl_mbrl", "torchrl_mbrl.envs", "torchrl_mbrl.models"])
def test_unknown_name_raises_attribute_error(package: str) -> None:
    module = importlib.import_module(package)
    with pytest.raises(AttributeError, match="has no attribute 'NoSuchThing'"):
        module.NoSuchThing
    assert not hasattr(module, "NoSuchThing")


def test_torchrl_mbrl_imports_sb3_mbrl_only_in_the_registry() -> None:
    # DESIGN.md's layering: sb3_mbrl builds on torchrl_mbrl, never the other way round; the
    # `mbrl` CLI and the sweep's trainables reach MBPO through the one algorithm registry,
    # which names it as a string and imports it at run time. Any import statement, at module
    # level or inside a function.
    import ast
    from pathlib import Path

    import torchrl_mbrl

    root = Path(torchrl_mbrl.__file__).parent
    offenders = []
    for path in sorted(root.rglob("*.py")):
        if path == root / "registry.py":
            continue
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{path.relative_to(root)}:{node.lineno}" for n in names
                          if n == "sb3_mbrl" or n.startswith("sb3_mbrl.")]
    assert not offenders, f"torchrl_mbrl modules that import sb3_mbrl: {offenders}"
