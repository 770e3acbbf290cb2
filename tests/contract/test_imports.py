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


#: old module path -> where its names live now (each old path is a thin re-exporting alias;
#: the first module named exports nothing the alias lacks)
MOVED = {
    "torchrl_mbrl.config": "torchrl_mbrl._common.config",
    "torchrl_mbrl.io": "torchrl_mbrl._common.serialization",
    "torchrl_mbrl.checks": "torchrl_mbrl._common.nonfinite",
    "torchrl_mbrl._lazy": "torchrl_mbrl._common.lazy",
    "torchrl_mbrl.experiment": "torchrl_mbrl.runs.run_dir",
    "torchrl_mbrl.lenses": "torchrl_mbrl.diagnostics.lenses",
    "torchrl_mbrl.lens_report": "torchrl_mbrl.diagnostics.report",
    "torchrl_mbrl.value": "torchrl_mbrl.pets.terminal_value torchrl_mbrl.pets.config",
    "sb3_mbrl.value": "sb3_mbrl.critic_value",
}

#: names users imported from the old paths (the docs' reference and examples of earlier
#: releases), each of which must still import from there
OLD_NAMES = {
    "torchrl_mbrl.config": ["Config", "option", "spawn_seeds"],
    "torchrl_mbrl.io": ["CheckpointError", "atomic_write", "load_checkpoint", "save_checkpoint",
                        "checkpoint_kind"],
    "torchrl_mbrl.checks": ["NonFiniteError", "check_transition", "is_finite"],
    "torchrl_mbrl.experiment": ["RunDirMixin", "RunLogger", "default_run_dir", "train_cli"],
    "torchrl_mbrl.lenses": ["LENS_KEYS", "OPEN_LOOP_HORIZONS", "decision_metrics",
                            "model_lens_metrics", "model_spread", "off_support_fraction"],
    "torchrl_mbrl.lens_report": ["report_run", "load_rows", "main"],
    "torchrl_mbrl.value": ["ValueConfig", "ValueLearner", "SACValueLearner", "TDValueLearner",
                           "make_value_learner"],
    "sb3_mbrl.value": ["SACStateValue"],
    "torchrl_mbrl.pets": ["PETS", "PETSConfig", "SEED_STREAMS", "DEFAULT_ENV", "cli_main"],
    "torchrl_mbrl.pilco.trainer": ["PILCO", "PILCOConfig", "SEED_STREAMS", "cli_main"],
    "sb3_mbrl.mbpo": ["MBPO", "MBPOConfig", "SACOptions", "cli_main"],
    "sb3_mbrl.buffers": ["MixedReplayBuffer", "ModelPool"],
    "torchrl_mbrl.planners.pets_planner": ["PETSPlanner", "PlanEvaluation", "ON_NONFINITE",
                                           "PROPAGATIONS"],
}


@pytest.mark.parametrize("old", sorted(MOVED))
def test_an_old_module_path_re_exports_the_new_one(old: str) -> None:
    alias = importlib.import_module(old)
    homes = [importlib.import_module(m) for m in MOVED[old].split()]
    assert set(homes[0].__all__) <= set(alias.__all__)  # everything the new module exports
    for name in alias.__all__:
        home = next(h for h in homes if name in h.__all__)
        assert getattr(alias, name) is getattr(home, name), f"{old}.{name}"


@pytest.mark.parametrize("module", sorted(OLD_NAMES))
def test_names_import_from_where_they_did(module: str) -> None:
    namespace: dict[str, object] = {}
    exec(f"from {module} import {', '.join(OLD_NAMES[module])}", namespace)
    assert all(namespace[n] is not None for n in OLD_NAMES[module])
