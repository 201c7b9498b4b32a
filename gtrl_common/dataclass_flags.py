"""Frozen-dataclass configs -> argparse flags, tyro-style but dependency-free.

A config is a frozen dataclass whose fields each carry a one-line docstring (a string
literal right below the field). `add_arguments` turns every field into a `--field-name`
flag whose help is that docstring; `overrides` returns only the flags the user gave, so
`dataclasses.replace(preset, **overrides(ns, Cls))` layers them over a preset.
Validation lives in each dataclass's `__post_init__` and raises `GTRLError`.
"""
from __future__ import annotations

import argparse
import ast
import dataclasses
import functools
import inspect
import textwrap
import typing

from gtrl_common.errors import GTRLError


@functools.cache
def field_docs(cls) -> dict[str, str]:
    """Map field name -> the docstring written right below it in the class body."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError):
            continue
        body = tree.body[0].body
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _flag(name: str, prefix: str) -> str:
    return "--" + (prefix + name).replace("_", "-")


def _parser_for(tp):
    """argparse `type`/`nargs` for a field type; tuples become nargs='+'."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return {"type": args[0] if args else str, "nargs": "+"}
    if origin is typing.Union or str(origin) == "types.UnionType":
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _parser_for(args[0])
    if origin is typing.Literal:
        choices = typing.get_args(tp)
        return {"type": type(choices[0]), "choices": choices}
    return {"type": tp}


def add_arguments(parser: argparse.ArgumentParser, cls, prefix: str = "",
                  skip: tuple[str, ...] = ()) -> None:
    """Add one `--flag` per dataclass field (default None = 'not given')."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    group = parser.add_argument_group(f"{cls.__name__} fields")
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        default = f.default if f.default is not dataclasses.MISSING else None
        # argparse %-formats help strings ('%(default)s'): a literal % in a docstring
        # ("office 81 %") must be doubled or --help crashes
        help_ = f"{docs.get(f.name, '')} (default: {default!r})".replace("%", "%%")
        if tp is bool:
            group.add_argument(_flag(f.name, prefix), dest=prefix + f.name, default=None,
                               action=argparse.BooleanOptionalAction, help=help_)
        else:
            group.add_argument(_flag(f.name, prefix), dest=prefix + f.name, default=None,
                               help=help_, **_parser_for(tp))


def overrides(ns: argparse.Namespace, cls, prefix: str = "") -> dict:
    """The fields of `cls` that the user set on the command line."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        value = getattr(ns, prefix + f.name, None)
        if value is None:
            continue
        if typing.get_origin(hints[f.name]) is tuple:
            value = tuple(value)
        out[f.name] = value
    return out


def replace(cfg, **changes):
    """`dataclasses.replace` that names unknown fields instead of a TypeError."""
    names = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(changes) - names)
    if unknown:
        raise GTRLError(f"unknown {type(cfg).__name__} field(s) {unknown}; "
                        f"valid fields: {sorted(names)}")
    return dataclasses.replace(cfg, **changes)


def to_dict(cfg) -> dict:
    """JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)
