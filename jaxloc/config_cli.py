"""CLI flags generated from a frozen config dataclass, so a flag never re-declares a default.

:func:`add_config_args` adds one ``--field-name`` flag per chosen field; its help is the
field's attribute docstring, its type comes from the field's annotation (numbers are
range-checked with :mod:`jaxloc.cli`'s argparse types) and its default is ``None``: a flag
left out keeps the value of the config it is applied to (a preset), see
:func:`config_from_args`.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import textwrap
import typing
from typing import Any, Callable, Mapping, Sequence

from jaxloc.cli import positive_float, positive_int

_FLAG_TYPES: dict[Any, Callable[[str], Any]] = {int: positive_int, float: positive_float, str: str}


def attribute_docs(cls: type) -> dict[str, str]:
    """``{field: docstring}`` from the string literal written right below each field of the
    class body (one line, whitespace collapsed)."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:]):
        if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def add_config_args(parser: argparse.ArgumentParser, cls: type, only: Sequence[str],
                    types: Mapping[str, Callable[[str], Any]] | None = None,
                    title: str | None = None) -> None:
    """Add ``--<name>`` (underscores as dashes) for each field of dataclass ``cls`` in ``only``.

    ``int`` fields parse as positive integers and ``float`` fields as positive finite numbers
    unless ``types`` names another argparse type for the field (e.g. ``nonneg_int``); a
    ``bool`` field becomes the pair ``--name`` / ``--no-name``.
    """
    fields = {f.name for f in dataclasses.fields(cls)}
    hints = typing.get_type_hints(cls)
    docs = attribute_docs(cls)
    group = parser.add_argument_group(title or f"{cls.__name__} fields (default: the preset's)")
    for name in only:
        if name not in fields:
            raise ValueError(f"add_config_args: {cls.__name__} has no field {name!r}")
        flag = "--" + name.replace("_", "-")
        help_ = docs.get(name, "").replace("%", "%%")
        if hints[name] is bool and name not in (types or {}):  # --name / --no-name
            group.add_argument(flag, dest=name, action=argparse.BooleanOptionalAction,
                               default=None, help=help_)
            continue
        parse = (types or {}).get(name) or _FLAG_TYPES.get(hints[name])
        if parse is None:
            raise TypeError(f"add_config_args: no flag type for {cls.__name__}.{name} "
                            f"({hints[name]}); pass one in types=")
        group.add_argument(flag, dest=name, type=parse, default=None,
                           metavar=name.split("_")[-1].upper(), help=help_)


def config_from_args(config, args: argparse.Namespace, only: Sequence[str]):
    """``config`` with the fields in ``only`` that were given on the command line replaced."""
    given = {name: getattr(args, name) for name in only if getattr(args, name, None) is not None}
    return dataclasses.replace(config, **given)
