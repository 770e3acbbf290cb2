"""What a sweep runs: algorithms, trials (algo x env x setting x seed), targets, suites.

A *trial* is one run of an existing trainer (PETS, PILCO, MBPO or MBPO's SAC baseline) with
its normal run directory; a *group* is the trials that differ only in the seed. A *suite* is
a TOML file (``torchrl_mbrl/sweep/suites/*.toml``, or any path) listing groups with their
seeds, config overrides, a target (the threshold the report counts seeds against) and
published anchors.
"""

from __future__ import annotations

import ast
import dataclasses
import itertools
import json
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_mbrl import registry
from torchrl_mbrl.registry import ALGORITHMS

__all__ = [
    "ALGORITHMS",
    "Anchor",
    "Suite",
    "Target",
    "TrialSpec",
    "expand_trials",
    "load_suite",
    "parse_grid",
    "suite_names",
]

SUITES_DIR = Path(__file__).with_name("suites")


# the trials' own settings, applied to every trial's config (a suite cannot override them)
TRIAL_SETTINGS: dict[str, Any] = {"progress": False}


@dataclasses.dataclass(frozen=True)
class Target:
    """The threshold a seed reaches or not (the report's success rate and steps-to-target).

    Attributes:
        key: the row key compared: ``"return"``, or ``"success"`` (PETS' and PILCO's bool
            per episode / trial, MBPO's evaluation success rate in 0..1 for envs that report
            ``info["is_success"]``).
        threshold: reached when ``row[key] >= threshold`` (a bool counts as 0 / 1; the
            default for ``success`` is 1: a true bool, or every evaluation episode).
        within: the budget (in the algorithm's budget units: planned episodes, trials or
            env steps) by which it must be reached; ``None``: any time in the run.
        window: ``(first, last)`` budget units: reached when the *mean* of ``key`` over the
            rows in that window is ``>= threshold`` (no steps-to-target then).
        label: the report's wording.
    """

    key: str = "return"
    threshold: float = 0.0
    within: float | None = None
    window: tuple[float, float] | None = None
    label: str = ""

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Target:
        data = dict(data)
        unknown = set(data) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"target: unknown keys {sorted(unknown)}")
        if data.get("window") is not None:
            data["window"] = tuple(float(v) for v in data["window"])
        if data.get("key") == "success" and "threshold" not in data:
            data["threshold"] = 1.0
        return cls(**data)

    def describe(self) -> str:
        if self.label:
            return self.label
        if self.window is not None:
            lo, hi = self.window
            return f"mean {self.key} over {lo:g}-{hi:g} >= {self.threshold:g}"
        by = "" if self.within is None else f" by {self.within:g}"
        if self.key == "success" and self.threshold == 1:
            return f"success{by}"
        return f"{self.key} >= {self.threshold:g}{by}"


@dataclasses.dataclass(frozen=True)
class Anchor:
    """A published number shown beside ours: ``value`` of ``key`` at ``env_steps`` (or at the
    end of the run when ``env_steps`` is None) for the groups of ``algo`` on ``env``."""

    algo: str
    env: str
    value: float
    source: str
    env_steps: int | None = None
    key: str = "return"
    note: str = ""

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Anchor:
        if not data.get("source"):
            raise ValueError(f"anchor {dict(data)} has no source: a published number needs one.")
        return cls(**data)


@dataclasses.dataclass(frozen=True)
class TrialSpec:
    """One trial: ``algo`` on ``env`` with config ``overrides`` (flat names) and ``seed``.

    ``setting`` labels the overrides that distinguish the group (``"preset"`` when none);
    ``trial_id`` names the trial's run directory (``<sweep>/runs/<trial_id>``).
    """

    algo: str
    env: str
    seed: int
    overrides: tuple[tuple[str, Any], ...] = ()
    setting: str = "preset"
    target: Target | None = None

    @classmethod
    def make(cls, algo: str, env: str, seed: int, overrides: Mapping[str, Any] | None = None,
             setting: str | None = None, target: Target | None = None) -> TrialSpec:
        """A trial from an overrides dict (``setting`` defaults to their label), its config
        built now so a wrong name or value fails here.

        Examples:
            >>> TrialSpec.make("pets", "Pendulum-v1", 0, {"planning_horizon": 15}).trial_id
            'pets-Pendulum-v1-planning_horizon=15-s0'
        """
        overrides = dict(overrides or {})
        spec = cls(algo, env, int(seed), _freeze(overrides),
                   _label(overrides) if setting is None else setting, target)
        spec.config()
        return spec

    @property
    def group(self) -> tuple[str, str, str]:
        return self.algo, self.env, self.setting

    @property
    def trial_id(self) -> str:
        setting = "" if self.setting == "preset" else "-" + _safe(self.setting)
        return f"{self.algo}-{_safe(self.env)}{setting}-s{self.seed}"

    def config(self) -> Any:
        """The trial's config object (validates the override names and values).

        Raises:
            ValueError: an MBPO/SAC trial whose ``steps`` is shorter than one
                ``epoch_length``: its trainer logs one evaluation row per epoch, so the trial
                would end without a result.
        """
        algo = registry.get(self.algo)
        config = algo.make_config(self.env, dict(self.overrides), **TRIAL_SETTINGS)
        if algo.sb3 and config.steps_below_one_epoch:
            raise ValueError(
                f"{self.algo} on {self.env}: steps={config.steps} is less than one epoch "
                f"(epoch_length={config.epoch_length}), so the trial would log no evaluation "
                "row and end without a result; set epoch_length <= steps (e.g. "
                f"--grid epoch_length={config.steps})."
            )
        return config

    def to_dict(self) -> dict[str, Any]:
        return {
            "algo": self.algo, "env": self.env, "seed": self.seed,
            "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides},
            "setting": self.setting,
            "target": None if self.target is None else dataclasses.asdict(self.target),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TrialSpec:
        """Inverse of :meth:`to_dict` (other keys, e.g. ``trial.json``'s ``code``, ignored)."""
        target = data.get("target")
        return cls(
            algo=data["algo"], env=data["env"], seed=int(data["seed"]),
            overrides=_freeze(data.get("overrides") or {}), setting=data.get("setting", "preset"),
            target=None if target is None else Target.from_dict(target),
        )


def _safe(text: str) -> str:
    return "".join(c if c.isalnum() or c in "-_.=," else "_" for c in text)


def _freeze(overrides: Mapping[str, Any]) -> tuple[tuple[str, Any], ...]:
    return tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in overrides.items())


def _label(overrides: Mapping[str, Any]) -> str:
    if not overrides:
        return "preset"
    return ",".join(
        f"{k}={'x'.join(map(str, v)) if isinstance(v, (list, tuple)) else v}"
        for k, v in overrides.items()
    )


# -- grids (the CLI's --grid / --set) --------------------------------------------------------
def _split_top(text: str) -> list[str]:
    """Split on commas outside brackets: ``"[200,200],[64,64]"`` -> two items."""
    parts, depth, cur = [], 0, ""
    for ch in text:
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
        else:
            cur += ch
    parts.append(cur)
    return [p.strip() for p in parts if p.strip()]


def _value(text: str) -> Any:
    low = text.lower()
    if low in ("none", "null"):
        return None
    if low in ("true", "false"):
        return low == "true"
    try:
        value = ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text
    return tuple(value) if isinstance(value, list) else value


def parse_grid(items: Iterable[str], *, single: bool = False) -> dict[str, list[Any]]:
    """``["planning_horizon=15,25", "hidden_sizes=[200,200],[64,64]"]`` ->
    ``{"planning_horizon": [15, 25], "hidden_sizes": [(200, 200), (64, 64)]}``.

    With ``single=True`` (``--set``) each name takes one value (a list value stays one value).

    Examples:
        >>> parse_grid(["planning_horizon=15,25", "propagation=tsinf"])
        {'planning_horizon': [15, 25], 'propagation': ['tsinf']}
        >>> parse_grid(["hidden_sizes=[64,64]", "max_epochs=none"], single=True)
        {'hidden_sizes': [(64, 64)], 'max_epochs': [None]}
    """
    out: dict[str, list[Any]] = {}
    for item in items:
        name, sep, values = item.partition("=")
        if not sep or not name.strip() or not values.strip():
            raise ValueError(f"expected NAME=VALUE[,VALUE...], got {item!r}")
        name = name.strip().replace("-", "_")
        vals = [values.strip()] if single else _split_top(values)
        out[name] = [_value(v) for v in vals]
    return out


def expand_trials(
    algos: Sequence[str],
    envs: Sequence[str],
    seeds: Sequence[int],
    *,
    grid: Mapping[str, Sequence[Any]] | None = None,
    fixed: Mapping[str, Any] | None = None,
    target: Target | None = None,
) -> list[TrialSpec]:
    """Every algo x env x grid point x seed (seed innermost), each config validated now.

    ``fixed`` overrides go to every trial without entering the group label; ``grid`` points
    name the group's setting.
    """
    grid = dict(grid or {})
    names = list(grid)
    trials = []
    for algo, env in itertools.product(algos, envs):
        registry.get(algo)
        for point in itertools.product(*(grid[n] for n in names)):
            setting = dict(zip(names, point))
            for seed in seeds:
                spec = TrialSpec(
                    algo, env, int(seed), _freeze({**dict(fixed or {}), **setting}),
                    _label(setting), target,
                )
                spec.config()
                trials.append(spec)
    return trials


# -- suites ---------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class Suite:
    """A suite file's content: ``name``, ``description``, the trials and the anchors."""

    name: str
    description: str
    trials: tuple[TrialSpec, ...]
    anchors: tuple[Anchor, ...] = ()
    cost: str = ""

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name, "description": self.description, "cost": self.cost,
            "trials": [t.to_dict() for t in self.trials],
            "anchors": [dataclasses.asdict(a) for a in self.anchors],
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Suite:
        return cls(
            name=data["name"], description=data.get("description", ""),
            trials=tuple(TrialSpec.from_dict(t) for t in data["trials"]),
            anchors=tuple(Anchor.from_dict(a) for a in data.get("anchors", ())),
            cost=data.get("cost", ""),
        )


def suite_names() -> list[str]:
    """The suites shipped with the package (``torchrl_mbrl/sweep/suites/*.toml``)."""
    return sorted(p.stem for p in SUITES_DIR.glob("*.toml"))


def load_suite(name_or_path: str | Path, *, seeds: Sequence[int] | None = None) -> Suite:
    """Read a suite: a shipped name (``"smoke"``) or a TOML file path.

    The file has ``name``, ``description``, ``cost``, ``[[group]]`` tables (``algo``, ``env``,
    ``seeds``, ``setting`` (label, default ``"preset"``), ``[group.overrides]`` (flat config
    names), ``[group.target]`` (:class:`Target`)) and ``[[anchor]]`` tables
    (:class:`Anchor`). Every trial's config is built now, so a misspelt option fails before
    any trial starts. ``seeds`` replaces every group's seeds.

    Examples:
        >>> suite = load_suite("smoke")
        >>> sorted({t.algo for t in suite.trials})
        ['mbpo', 'pets', 'pilco', 'sac']
    """
    path = Path(name_or_path)
    if not path.suffix and not path.exists():
        path = SUITES_DIR / f"{name_or_path}.toml"
        if not path.exists():
            raise FileNotFoundError(
                f"no suite {name_or_path!r}; shipped suites: {', '.join(suite_names())} "
                "(or pass a .toml file's path)"
            )
    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    data = tomllib.loads(path.read_text())
    trials: list[TrialSpec] = []
    for i, group in enumerate(data.get("group", [])):
        group = dict(group)
        unknown = set(group) - {"algo", "env", "seeds", "setting", "overrides", "target"}
        if unknown:
            raise ValueError(f"{path}: group {i}: unknown keys {sorted(unknown)}")
        overrides = dict(group.get("overrides", {}))
        target = Target.from_dict(group["target"]) if "target" in group else None
        setting = group.get("setting") or _label(overrides)
        for seed in seeds if seeds is not None else group.get("seeds", [0, 1, 2]):
            spec = TrialSpec(group["algo"], group["env"], int(seed), _freeze(overrides),
                             setting, target)
            try:
                spec.config()
            except (TypeError, ValueError) as err:
                raise ValueError(f"{path}: group {i} ({group['algo']} on {group['env']}): "
                                 f"{err}") from err
            trials.append(spec)
    ids = [t.trial_id for t in trials]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"{path}: trials named twice (give the groups a setting): {dup}")
    return Suite(
        name=data.get("name", path.stem), description=data.get("description", ""),
        trials=tuple(trials), anchors=tuple(Anchor.from_dict(a) for a in data.get("anchor", [])),
        cost=data.get("cost", ""),
    )


def dumps(value: Any) -> str:
    return json.dumps(value, indent=2, default=str)
