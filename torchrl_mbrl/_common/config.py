"""Config dataclasses shared by PETS, PILCO and MBPO: defaults, presets, CLI flags, seeds.

Each algorithm has one plain dataclass (a subclass of :class:`Config`) holding every default of
the algorithm, in one place. Constructor keywords override its fields (flat names, also for
fields of nested sub-configs), presets are named overrides (``PETSConfig.preset("Pendulum-v1")``)
used alike by Python and the CLI, ``config.json`` is :meth:`Config.to_dict`, and
:meth:`Config.add_arguments` generates the CLI flags from the fields (one declaration per
option). :func:`spawn_seeds` derives every random stream of a run from one seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import difflib
import json
import types
import typing
from collections.abc import Iterator, Mapping, Sequence
from typing import Any, ClassVar, Literal, TypeVar

import numpy as np

from torchrl_mbrl._common.plain import to_plain

__all__ = ["Config", "option", "spawn_seeds"]

C = TypeVar("C", bound="Config")
_MISSING: Any = dataclasses.MISSING


def option(
    default: Any = _MISSING,
    *,
    default_factory: Any = _MISSING,
    help: str = "",
    flag: str | None = None,
    cli: bool = True,
) -> Any:
    """A config field with its CLI help.

    Args:
        default: the field's default (immutable values; tuples, not lists).

    Keyword Args:
        default_factory: for mutable defaults (dicts).
        help (str): the flag's help text (also the field's documentation).
        flag (str, optional): the CLI flag (default ``--`` + the field name with dashes),
            e.g. ``"--ensemble-size"`` for ``num_members``.
        cli (bool): whether the field gets a CLI flag (``False`` for dicts of extra keywords).

    Examples:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Demo(Config):
        ...     horizon: int = option(15, help="planning horizon")
        >>> Demo().replace(horizon=20).horizon
        20
    """
    metadata = {"help": help, "flag": flag, "cli": cli}
    if default_factory is not _MISSING:
        return dataclasses.field(default_factory=default_factory, metadata=metadata)
    return dataclasses.field(default=default, metadata=metadata)


def _hints(cls: type) -> dict[str, Any]:
    # Sub-configs declared with ``default_factory=SubConfig`` resolve even where the class is
    # not a module global (a config defined inside a function or a doctest).
    local = {
        f.default_factory.__name__: f.default_factory
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if isinstance(f.default_factory, type)
    }
    return typing.get_type_hints(cls, localns=local)


def _strip_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], True
    return tp, False


def _is_config_type(tp: Any) -> bool:
    return isinstance(tp, type) and issubclass(tp, Config)


def _convert(tp: Any, value: Any, where: str) -> Any:
    """Convert a JSON/CLI value to the annotated type (lists -> tuples, dicts -> sub-configs)."""
    inner, optional = _strip_optional(tp)
    if value is None:
        if optional or inner is Any:
            return None
        raise TypeError(f"{where} cannot be None.")
    if _is_config_type(inner):
        if isinstance(value, inner):
            return value
        if not isinstance(value, Mapping):
            raise TypeError(f"{where} must be a {inner.__name__} or a dict, got {value!r}.")
        return inner.from_dict(value)
    origin = typing.get_origin(inner)
    if origin is tuple:
        return tuple(value)
    if origin is Literal:
        if value not in typing.get_args(inner):
            raise ValueError(f"{where} must be one of {typing.get_args(inner)}, got {value!r}.")
        return value
    if inner is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if origin is dict or inner is dict:
        return dict(value)
    return value


class Config:
    """Base class of the algorithms' config dataclasses.

    Subclasses are ``@dataclasses.dataclass`` classes whose fields are declared with
    :func:`option`; a field may itself be a :class:`Config` (a nested sub-config, e.g. the
    planner of PETS). Leaf field names are unique across the nesting, so overrides can be flat.

    Class attributes:
        algo (str): the algorithm's name (``"pets"``, ``"pilco"``, ``"mbpo"``).
        presets (dict): name (usually an env id) -> overrides (flat or nested) with the
            measurement behind them in a comment; :meth:`preset` / :meth:`for_env` build them.

    Examples:
        >>> import dataclasses
        >>> @dataclasses.dataclass
        ... class Inner(Config):
        ...     width: int = option(200, help="hidden width")
        >>> @dataclasses.dataclass
        ... class Outer(Config):
        ...     steps: int = option(10, help="steps")
        ...     inner: Inner = option(default_factory=Inner)
        ...     presets: typing.ClassVar[dict] = {"small": {"width": 32}}
        >>> cfg = Outer.preset("small").replace(steps=3)
        >>> cfg.to_dict()
        {'steps': 3, 'inner': {'width': 32}}
        >>> Outer.from_dict(cfg.to_dict()) == cfg
        True
        >>> Outer().replace(widht=3)
        Traceback (most recent call last):
        ...
        TypeError: Outer has no option 'widht' (did you mean 'width'?)...
    """

    presets: ClassVar[dict[str, dict[str, Any]]] = {}
    algo: ClassVar[str] = ""  # the algorithm's name ("pets", ...): run dirs, checkpoint kinds

    # -- construction -------------------------------------------------------------------------
    @classmethod
    def _fields(cls) -> Iterator[tuple[dataclasses.Field, Any]]:
        hints = _hints(cls)
        for f in dataclasses.fields(cls):  # type: ignore[arg-type]
            yield f, hints[f.name]

    @classmethod
    def leaf_paths(cls) -> dict[str, tuple[str, ...]]:
        """Flat option name -> path through the nested configs (e.g. ``("planner", "top_k")``)."""
        paths: dict[str, tuple[str, ...]] = {}
        for f, tp in cls._fields():
            inner, _ = _strip_optional(tp)
            if _is_config_type(inner):
                for name, sub in inner.leaf_paths().items():
                    if name in paths:
                        raise TypeError(f"{cls.__name__}: option {name!r} is declared twice.")
                    paths[name] = (f.name, *sub)
            else:
                if f.name in paths:
                    raise TypeError(f"{cls.__name__}: option {f.name!r} is declared twice.")
                paths[f.name] = (f.name,)
        return paths

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        """Build from :meth:`to_dict`'s output (``config.json``); unknown keys raise."""
        data = dict(data)
        kwargs: dict[str, Any] = {}
        for f, tp in cls._fields():
            if f.name in data:
                kwargs[f.name] = _convert(tp, data.pop(f.name), f"{cls.__name__}.{f.name}")
        if data:
            raise TypeError(cls._unknown_message(sorted(data)[0]))
        return cls(**kwargs)

    @classmethod
    def _unknown_message(cls, name: str) -> str:
        known = sorted(cls.leaf_paths())
        close = difflib.get_close_matches(name, known, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        return f"{cls.__name__} has no option {name!r}{hint}; options: {', '.join(known)}."

    def replace(self: C, **overrides: Any) -> C:
        """A copy with ``overrides`` applied: flat leaf names (``top_k=10``) or a sub-config's
        name with a dict / config (``planner={"top_k": 10}``). Unknown names raise ``TypeError``
        naming the closest option."""
        nested: dict[str, Any] = {}
        top: dict[str, Any] = {}
        paths = self.leaf_paths()
        names = {f.name: tp for f, tp in self._fields()}
        for key, value in overrides.items():
            if key in names:
                inner, _ = _strip_optional(names[key])
                if _is_config_type(inner) and isinstance(value, Mapping):
                    nested.setdefault(key, {}).update(value)
                else:
                    top[key] = _convert(names[key], value, f"{type(self).__name__}.{key}")
            elif key in paths:
                path = paths[key]
                nested.setdefault(path[0], {})[key] = value
            else:
                raise TypeError(self._unknown_message(key))
        for key, sub_overrides in nested.items():
            top[key] = getattr(self, key).replace(**sub_overrides)
        return dataclasses.replace(self, **top)  # type: ignore[type-var]

    @classmethod
    def preset(cls: type[C], name: str) -> C:
        """The named preset (``KeyError`` listing the presets for an unknown name)."""
        if name not in cls.presets:
            raise KeyError(
                f"{cls.__name__} has no preset {name!r}; presets: {', '.join(sorted(cls.presets))}."
            )
        return cls().replace(**cls.presets[name])

    @classmethod
    def for_env(cls: type[C], env_id: str | None) -> C:
        """The preset named ``env_id`` when there is one, else the defaults."""
        return cls.preset(env_id) if env_id in cls.presets else cls()

    # -- serialisation ------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able dict (tuples become lists); :meth:`from_dict` inverts it."""
        out: dict[str, Any] = {}
        for f, _ in self._fields():
            value = getattr(self, f.name)
            out[f.name] = value.to_dict() if isinstance(value, Config) else to_plain(value)
        return out

    def flat(self) -> dict[str, Any]:
        """Leaf name -> value over the whole nesting."""
        out: dict[str, Any] = {}
        for name, path in self.leaf_paths().items():
            value: Any = self
            for part in path:
                value = getattr(value, part)
            out[name] = value
        return out

    # -- CLI ----------------------------------------------------------------------------------
    @classmethod
    def add_arguments(
        cls, parser: argparse.ArgumentParser, *, skip: Sequence[str] = ()
    ) -> None:
        """Add one flag per leaf field (``cli=True``) to ``parser``, grouped by sub-config.

        A flag left out is absent from the parsed namespace (``argparse.SUPPRESS``), so
        :meth:`overrides_from_args` returns only what the user set, an explicit ``none`` for
        an ``X | None`` field included; the help text shows the config default.
        """
        cls._add(parser, parser, skip=set(skip), group_title=None)

    @classmethod
    def _add(
        cls, parser: argparse.ArgumentParser, group: Any, *, skip: set[str], group_title: str | None
    ) -> None:
        defaults = cls()
        for f, tp in cls._fields():
            inner, optional = _strip_optional(tp)
            if _is_config_type(inner):
                title = f.metadata.get("help") or f.name
                inner._add(parser, parser.add_argument_group(title), skip=skip, group_title=title)
                continue
            if not f.metadata.get("cli", True) or f.name in skip:
                continue
            flag = f.metadata.get("flag") or "--" + f.name.replace("_", "-")
            help_text = f"{f.metadata.get('help', '')} (default: {getattr(defaults, f.name)!r})"
            # SUPPRESS: a flag left out is absent from the namespace, so "--cap none" (an
            # explicit None, e.g. to undo a preset's value) differs from "not given"
            kw: dict[str, Any] = {
                "dest": f.name, "default": argparse.SUPPRESS, "help": help_text,
            }
            origin = typing.get_origin(inner)
            if inner is bool:
                kw["action"] = argparse.BooleanOptionalAction
            elif origin is tuple:
                kw["nargs"] = "+"
                kw["type"] = typing.get_args(inner)[0]
            elif origin is Literal:
                kw["choices"] = list(typing.get_args(inner))
                kw["type"] = type(typing.get_args(inner)[0])
            elif inner in (int, float, str):
                kw["type"] = _nullable(inner) if optional else inner
            elif origin is dict or inner is dict:
                kw["type"] = json.loads
                kw["metavar"] = "JSON"
            else:
                kw["type"] = str
            group.add_argument(flag, **kw)

    @classmethod
    def overrides_from_args(cls, args: argparse.Namespace) -> dict[str, Any]:
        """The flat overrides the user set on the command line (flags left out are absent)."""
        names = set(cls.leaf_paths())
        return {k: v for k, v in vars(args).items() if k in names}


def _nullable(tp: type) -> Any:
    def parse(text: str) -> Any:
        return None if text.lower() == "none" else tp(text)

    parse.__name__ = tp.__name__
    return parse


def spawn_seeds(seed: int | None, names: Sequence[str]) -> dict[str, int | None]:
    """One independent seed per named random stream, all derived from ``seed``.

    ``numpy.random.SeedSequence(seed).spawn(len(names))``: no two streams share a seed, and a
    name keeps its seed when new names are appended. ``seed=None`` gives ``None`` everywhere
    (every stream seeds itself from the OS).

    Args:
        seed (int, optional): the run's seed.
        names (sequence of str): the streams, in a fixed order (append new ones at the end).

    Returns:
        dict: name -> a 32-bit seed (or ``None``).

    Examples:
        >>> s = spawn_seeds(0, ["env", "model", "planner"])
        >>> len(set(s.values())) == 3 and s == spawn_seeds(0, ["env", "model", "planner"])
        True
        >>> spawn_seeds(0, ["env", "model"])["model"] == s["model"]
        True
    """
    names = list(names)
    if len(set(names)) != len(names):
        raise ValueError(f"stream names must be unique, got {names}.")
    if seed is None:
        return {n: None for n in names}
    children = np.random.SeedSequence(int(seed)).spawn(len(names))
    return {n: int(c.generate_state(1, np.uint32)[0]) for n, c in zip(names, children)}
