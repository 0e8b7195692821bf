"""Command-line flags generated from settings dataclasses, and deprecated spellings.

A settings object (a frozen dataclass such as :class:`~persim_agent.decisions.RewardSettings`)
documents each field with the string literal under it; :func:`add_fields` turns its fields into
``--flags`` whose help is that string (so the flag, the field and the docs say one thing), and
:func:`from_args` builds the object back from the parsed namespace. argparse rather than tyro:
the commands also take flags that are not settings (paths, backends, ``--json``), several
settings objects share one command, and old spellings stay for a release as
:class:`Deprecated` aliases, all of which argparse already does.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import inspect
import re
import sys
import textwrap
import types
import typing
from collections.abc import Sequence
from functools import cache
from typing import Any


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string literal right after it), base classes' first."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass) or klass is object:
            continue
        body = ast.parse(textwrap.dedent(inspect.getsource(klass))).body[0].body
        for stmt, after in zip(body, body[1:]):
            if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                    and isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant)
                    and isinstance(after.value.value, str)):
                docs[stmt.target.id] = " ".join(after.value.value.split())
    return docs


def _scalar(cls: type, name: str) -> type:
    """The field's type without ``| None`` (int, float, str or bool)."""
    hint = typing.get_type_hints(cls)[name]
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next(a for a in typing.get_args(hint) if a is not type(None))
    if hint not in (int, float, str, bool):
        raise TypeError(f"{cls.__name__}.{name}: no flag for type {hint}")
    return hint


def flag_name(field: str) -> str:
    return "--" + field.replace("_", "-")


def add_fields(parser: argparse.ArgumentParser, classes: Sequence[type], only: Sequence[str] | None = None,
               types_: dict[str, Any] | None = None, choices: dict[str, Sequence[str]] | None = None,
               defaults: str | None = None) -> None:
    """A ``--flag`` per field of ``classes`` (the union of their fields, ``only`` those if given),
    unset (None) unless given, so that the settings' own defaults apply; the help is the field's
    docstring and every class's default (or the words ``defaults``, where the values come from
    elsewhere). ``types_`` replaces a field's argparse type (a checked integer, say)."""
    seen: dict[str, list[tuple[type, Any]]] = {}
    for cls in classes:
        for f in dataclasses.fields(cls):
            if (only is None or f.name in only) and f.init:
                seen.setdefault(f.name, []).append((cls, f.default))
    for name in (only or seen):
        owners = seen[name]
        cls = owners[0][0]
        doc = next((field_docs(c)[name] for c, _ in owners if name in field_docs(c)), "")
        kind = _scalar(cls, name)
        shown = defaults or ", ".join(f"{getattr(c, 'name', c.__name__)}: {d}" for c, d in owners
                                      if d is not dataclasses.MISSING and d is not None)
        help_ = doc + (f" (default {shown})" if shown else "")
        if kind is bool:
            parser.add_argument(flag_name(name), action="store_true", default=None, help=help_)
        else:
            kind = {int: ascii_int, float: ascii_float}.get(kind, kind)
            parser.add_argument(flag_name(name), type=(types_ or {}).get(name, kind), default=None,
                                choices=(choices or {}).get(name), help=help_.replace("%", "%%"))


def from_args(cls: type, args: argparse.Namespace, **values: Any) -> Any:
    """``cls`` from the namespace's given (non-None) values of its fields, then ``values``."""
    given = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
             if f.init and getattr(args, f.name, None) is not None}
    return cls(**{**given, **values})


#: a decimal number in ASCII (``--params`` values, SAC's ``ent_coef="auto_<x>"``)
DECIMAL = re.compile(r"[+-]?(\d+\.?\d*|\.\d+)([eE][+-]?\d+)?", re.ASCII)


def ascii_int(text: str) -> int:
    """``int`` for a flag: ASCII digits only (``int`` also takes ``1_0`` and other scripts' digits)."""
    if not re.fullmatch(r"\s*[+-]?[0-9]+\s*", text):
        raise ValueError(text)
    return int(text)


def ascii_float(text: str) -> float:
    """``float`` for a flag: ASCII only, no digit separators (``float`` also takes ``1_0`` and
    other scripts' digits)."""
    if not text.isascii() or "_" in text:
        raise ValueError(text)
    return float(text)


ascii_int.__name__, ascii_float.__name__ = "int", "float"   # argparse's "invalid int value: ..."


class Deprecated(argparse.Action):
    """An old spelling of a flag, kept for one release: stores into the new flag's destination and
    warns once on stderr. ``add_argument("--old", action=Deprecated, new="--new", dest="new")``."""

    def __init__(self, option_strings: list[str], dest: str, new: str, nargs: Any = None, **kw: Any):
        self.new = new
        kw["help"] = argparse.SUPPRESS   # works, warns, and is no longer shown
        super().__init__(option_strings, dest, nargs=nargs, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        warn_deprecated(option_string, self.new)
        setattr(namespace, self.dest, values if self.nargs != 0 else True)


def warn_deprecated(old: str, new: str) -> None:
    print(f"persim: warning: {old} is deprecated, use {new} (the old spelling goes in the next "
          f"release)", file=sys.stderr)
