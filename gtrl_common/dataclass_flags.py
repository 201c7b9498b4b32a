"""Frozen-dataclass configs -> argparse flags, tyro-style but dependency-free.

A config is a frozen dataclass whose fields each carry a one-line docstring (a string
literal right below the field). `add_arguments` turns every field into a `--field-name`
flag whose help is that docstring; `overrides` returns only the flags the user gave, so
`replace(preset, **overrides(ns, Cls))` layers them over a preset.
A field that is itself a config dataclass is a group: its fields become `--group.field-name`
flags under their own --help heading, and overrides name them `group.field` (dotted keys,
which `replace` routes into the group). Validation lives in each dataclass's `__post_init__`
and raises `GTRLError`.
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


def _group_type(tp):
    """The config dataclass a field of type `tp` nests, or None for a plain field."""
    return tp if isinstance(tp, type) and dataclasses.is_dataclass(tp) else None


def add_arguments(parser: argparse.ArgumentParser, cls, prefix: str = "",
                  skip: tuple[str, ...] = (), title: str | None = None,
                  description: str | None = None) -> None:
    """Add one `--flag` per dataclass field (default None = 'not given'); a nested config
    dataclass field adds its own group of `--prefix.field.name` flags."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    group = parser.add_argument_group(title or f"{cls.__name__} fields", description)
    nested = []
    for f in dataclasses.fields(cls):
        if f.name in skip or f.name.startswith("_"):
            continue
        tp = hints[f.name]
        if _group_type(tp):
            nested.append((f.name, tp))
            continue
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
    for name, tp in nested:           # after the plain fields: each group under its own heading
        add_arguments(parser, tp, f"{prefix}{name}.", title=f"{tp.__name__} fields "
                      f"({_flag(name, prefix)}.*)", description=docs.get(name, "").replace("%", "%%"))


def overrides(ns: argparse.Namespace, cls, prefix: str = "",
              skip: tuple[str, ...] = ()) -> dict:
    """The fields of `cls` that the user set on the command line (a nested group's as
    `group.field`), but those in `skip`."""
    hints = typing.get_type_hints(cls)
    out = {}
    for f in dataclasses.fields(cls):
        if f.name in skip:
            continue
        if _group_type(hints[f.name]):
            out.update({f"{f.name}.{k}": v for k, v in
                        overrides(ns, hints[f.name], f"{prefix}{f.name}.").items()})
            continue
        value = getattr(ns, prefix + f.name, None)
        if value is None:
            continue
        if typing.get_origin(hints[f.name]) is tuple:
            value = tuple(value)
        out[f.name] = value
    return out


def replace(cfg, **changes):
    """`dataclasses.replace` that names unknown fields instead of a TypeError. A nested group
    takes a whole config, a dict of its fields, or dotted `group.field` keys (applied in that
    order: the fields over the whole)."""
    names = {f.name for f in dataclasses.fields(cfg)}
    groups = {n for n in names if dataclasses.is_dataclass(getattr(cfg, n))}
    whole, parts = {}, {}
    for key, value in changes.items():
        head, dot, rest = key.partition(".")
        if dot and head in groups:
            parts.setdefault(head, {})[rest] = value
        elif key in groups and isinstance(value, dict):
            parts.setdefault(key, {}).update(value)
        else:
            whole[key] = value
    fields_of = lambda head: sorted(f.name for f in dataclasses.fields(getattr(cfg, head)))
    unknown = sorted(set(whole) - names)
    bad_groups = {head: sorted(set(k.partition(".")[0] for k in sub) - set(fields_of(head)))
                  for head, sub in parts.items()}
    if unknown or any(bad_groups.values()):
        unknown += [f"{head}.{k}" for head, keys in bad_groups.items() for k in keys]
        groups_help = "".join(f"; {head}.FIELD with FIELD one of {fields_of(head)}"
                              for head, keys in bad_groups.items() if keys)
        raise GTRLError(f"unknown {type(cfg).__name__} field(s) {unknown}; valid fields: "
                        f"{sorted(names - groups) + sorted(g + '.FIELD' for g in groups)}"
                        f"{groups_help}")
    for head, sub in parts.items():
        whole[head] = replace(whole.get(head, getattr(cfg, head)), **sub)
    return dataclasses.replace(cfg, **whole)


def to_dict(cfg) -> dict:
    """JSON-ready dict of a (nested) config dataclass."""
    return dataclasses.asdict(cfg)


def from_dict(cls, d: dict):
    """Inverse of `to_dict`: `cls` from a JSON dict (lists back to tuples where the field is a
    tuple, nested groups' dicts to their dataclasses); TypeError on fields `cls` lacks."""
    hints = typing.get_type_hints(cls)
    values = {}
    for k, v in d.items():
        tp = hints.get(k)
        if _group_type(tp) and isinstance(v, dict):
            v = from_dict(tp, v)
        elif isinstance(v, list) and typing.get_origin(tp) is tuple:
            v = tuple(tuple(x) if isinstance(x, list) else x for x in v)
        values[k] = v
    return cls(**values)
