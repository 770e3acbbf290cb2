"""A griffe extension: config fields declared with ``torchrl_mbrl._common.config.option`` render as
their default value, documented by their help text and command-line flag.

``horizon: int = option(15, flag="--horizon", help="planning horizon")`` would otherwise
show the ``option(...)`` call as the field's value and in the dataclass signature.
"""

from __future__ import annotations

import ast
from typing import Any

import griffe


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


class ConfigOptions(griffe.Extension):
    def on_attribute_instance(self, *, node: Any, attr: griffe.Attribute, **kwargs: Any) -> None:
        value = getattr(node, "value", None)
        if not isinstance(value, ast.Call):
            return
        func = value.func
        name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
        if name != "option":
            return
        factory = _keyword(value, "default_factory")
        if value.args:
            attr.value = ast.unparse(value.args[0])
        elif factory is not None:
            attr.value = f"{ast.unparse(factory)}()"
        help_node, flag_node = _keyword(value, "help"), _keyword(value, "flag")
        text = ast.literal_eval(help_node) if help_node is not None else ""
        cli = _keyword(value, "cli")
        if cli is not None and ast.literal_eval(cli) is False:
            flag = "no command-line flag"
        elif flag_node is not None and ast.literal_eval(flag_node):
            flag = f"flag `{ast.literal_eval(flag_node)}`"
        else:
            flag = f"flag `--{attr.name.replace('_', '-')}`"
        doc = f"{text[0].upper() + text[1:] if text else ''}{'.' if text else ''} ({flag})"
        attr.docstring = griffe.Docstring(doc.strip(), parent=attr)
