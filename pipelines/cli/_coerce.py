"""Option and argument values converted without pydantic where the value is plain.

Typer (0.29) converts every value of the command being run through a pydantic ``TypeAdapter``
built on first use: importing pydantic and building the adapters costs about a tenth of a second
of each ``bore`` command (a third of ``bore query``'s start-up beside DuckDB). For the annotations
``bore`` uses (``str``, ``int``, ``float``, ``bool``, ``Path``, enums, lists of them) a plain value
is converted here, exactly as Typer's adapter converts it; anything else (a value out of range, a
bad number, an unknown choice, an annotation not listed) goes to Typer's own conversion, which
gives its usual result or its usual error message. ``tests/test_startup.py`` compares both on
sample values.

:func:`install` is called by ``_help.BoreCommand`` / ``BoreGroup`` for their parameters. It relies
on Typer's ``_TyperParameter._runtime_param`` (the converter it builds lazily): with another Typer
that has none, nothing is installed and Typer converts every value as usual.
"""
from __future__ import annotations

import enum
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from typer._coercion import RuntimeParam, build_runtime_param
from typer._param_types import coerce_cli_choice, coerce_cli_path

__all__ = ["PlainParam", "install", "plain_param"]

_INT = re.compile(r"-?[0-9]+")
_FLOAT = re.compile(r"-?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][-+]?[0-9]+)?")


class _Fallback(Exception):
    """The value is not a plain one: Typer's own conversion decides."""


@dataclass(frozen=True)
class PlainParam(RuntimeParam):
    """Converts plain values itself, anything else through Typer's converter (built when needed)."""

    descriptor: Any = None

    def _typer(self) -> RuntimeParam:
        built = self.__dict__.get("_built")
        if built is None:
            built = build_runtime_param(self.descriptor)
            object.__setattr__(self, "_built", built)
        return built

    def _coerce_value(self, value: Any, param, ctx) -> Any:
        try:
            if self.descriptor.is_list:
                items = value if isinstance(value, (list, tuple)) else [value]
                inner = self.descriptor.annotation.__args__[0]
                return [self._one(inner, v, param, ctx) for v in items]
            return self._one(self.annotation, value, param, ctx)
        except _Fallback:
            return self._typer()._coerce_value(value, param=param, ctx=ctx)

    def _one(self, kind, value, param, ctx):
        info = self.parameter_info
        if kind is str:
            if isinstance(value, str):
                return value
        elif kind is bool:
            if isinstance(value, bool):
                return value
        elif kind is int or kind is float:
            return self._number(kind, value)
        elif kind is Path:
            if isinstance(value, str):
                value = Path(value)
            if isinstance(value, Path):  # the stat checks (exists, file_okay, ...) are Typer's own
                return coerce_cli_path(value, info, path_type=info.path_type or Path, param=param, ctx=ctx)
        elif isinstance(kind, type) and issubclass(kind, enum.Enum):
            try:
                return coerce_cli_choice(value, choices=list(kind), case_sensitive=info.case_sensitive, ctx=ctx)
            except ValueError:
                pass
        raise _Fallback

    def _number(self, kind, value):
        info = self.parameter_info
        if isinstance(value, bool) or info.clamp:
            raise _Fallback
        if isinstance(value, str):
            if not (_INT if kind is int else _FLOAT).fullmatch(value):
                raise _Fallback
            value = kind(value)
        elif kind is int and isinstance(value, int):
            pass
        elif kind is float and isinstance(value, (int, float)) and value == value and abs(value) != float("inf"):
            value = float(value)
        else:
            raise _Fallback
        if (info.min is not None and value < info.min) or (info.max is not None and value > info.max):
            raise _Fallback
        return value


_PLAIN = (str, bool, int, float, Path)


def plain_param(descriptor) -> PlainParam | None:
    """A :class:`PlainParam` for a parameter's Typer ``type_descriptor``, or None when its
    annotation is not one converted here (a file, a parser, a tuple, a datetime...)."""
    info = descriptor.parameter_info
    if descriptor.is_file or getattr(info, "parser", None) is not None or getattr(info, "click_type", None) is not None:
        return None
    kind = descriptor.annotation
    if descriptor.is_list:
        args = getattr(kind, "__args__", ())
        if len(args) != 1:
            return None
        kind = args[0]
    elif getattr(kind, "__args__", None):
        return None
    if kind is Path and info.path_type not in (None, Path):
        return None
    if not (kind in _PLAIN or (isinstance(kind, type) and issubclass(kind, enum.Enum))):
        return None
    return PlainParam(parameter_info=info, annotation=descriptor.annotation, descriptor=descriptor)


def install(params) -> None:
    """Give each of ``params`` (a click command's) a :class:`PlainParam` where one applies."""
    for p in params:
        descriptor = getattr(p, "type_descriptor", None)
        if descriptor is None or getattr(p, "_runtime_param", "absent") is not None:
            continue
        converter = plain_param(descriptor)
        if converter is not None:
            p._runtime_param = converter
