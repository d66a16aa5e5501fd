"""How ``bore --help`` and ``bore COMMAND --help`` look: click's conventions (as the duckdb and
dagster command lines print them) instead of Typer's own when rich is off.

- arguments in upper case, ``RUN_DIRS...`` (Typer: ``{run_dirs}...`` in the usage line and
  ``run_dirs... <list[Path]>`` in the list);
- option values by type, ``--frames INTEGER``, ``--store PATH``, ``--format [table|csv|json]``
  (Typer: ``<int range>``, ``<path>``), unless the option names its own ``metavar``;
- a command's summary in ``bore --help`` is its docstring's whole first sentence, wrapped, never
  cut (click cuts it at ~45 characters with ``...``, or at the first ``eq.``).
"""
from __future__ import annotations

import re

from typer.core import TyperCommand, TyperGroup

from ._coerce import install as _plain_values

__all__ = ["BoreCommand", "BoreGroup", "first_sentence", "type_metavar"]


_TYPE_NAMES = {"int": "INTEGER", "float": "FLOAT", "str": "TEXT", "path": "PATH", "bool": "BOOLEAN"}


def type_metavar(param) -> str:
    """Click's name for the type of values an option takes (``INTEGER``, ``[a|b]``, ...)."""
    desc = getattr(param, "type_descriptor", None)
    if desc is not None and desc.is_choice and desc.choices is not None:
        return "[" + "|".join(str(getattr(c, "value", c)) for c in desc.choices) + "]"
    bare = param.bare_type() if hasattr(param, "bare_type") else "str"
    inner = bare[5:-1] if bare.startswith("list[") else bare
    return _TYPE_NAMES.get(inner.lower(), "TEXT")


def first_sentence(text: str | None) -> str:
    """The first sentence of a docstring's first paragraph: up to a full stop followed by a space and
    a capital letter (so ``eq. 14`` or ``e.g. x`` do not end it), or the whole paragraph."""
    para = " ".join((text or "").strip().split("\n\n")[0].split())
    m = re.search(r"\.(?=\s+[A-Z])", para)
    return para[:m.end()] if m else para


def _argument_name(param) -> str:
    name = (param.metavar or param.name or "").upper()
    return name + ("..." if param.nargs != 1 else "")


class BoreCommand(TyperCommand):
    """A Typer command with click's help conventions (see the module docstring)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for p in self.params:
            if p.param_type_name == "option" and p.metavar is None and not p.is_flag and not p.count:
                p.metavar = type_metavar(p)
        _plain_values(self.params)  # plain values converted without pydantic (``_coerce``)

    def get_short_help_str(self, limit: int = 45) -> str:
        return self.short_help or first_sentence(self.help)

    def get_help_option(self, ctx):
        opt = super().get_help_option(ctx)
        if opt is not None:
            _plain_values([opt])
        return opt

    def collect_usage_pieces(self, ctx) -> list[str]:
        pieces = [self.options_metavar] if self.options_metavar else []
        for p in self.get_params(ctx):
            if p.param_type_name == "argument":
                name = _argument_name(p)
                pieces.append(name if p.required else f"[{name}]")
        return pieces

    def format_options(self, ctx, formatter) -> None:
        args, opts = [], []
        for p in self.get_params(ctx):
            rec = p.get_help_record(ctx)
            if rec is None:
                continue
            if p.param_type_name == "argument":
                args.append((_argument_name(p), rec[1]))
            else:
                opts.append(rec)
        if args:
            with formatter.section("Arguments"):
                formatter.write_dl(args)
        if opts:
            with formatter.section("Options"):
                formatter.write_dl(opts)


class BoreGroup(TyperGroup):
    """A command group whose listing shows each command's whole first sentence (and whose own
    options, if any, take click's value names, as :class:`BoreCommand`'s)."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        for p in self.params:
            if p.param_type_name == "option" and p.metavar is None and not p.is_flag and not p.count:
                p.metavar = type_metavar(p)
        _plain_values(self.params)  # plain values converted without pydantic (``_coerce``)

    def get_short_help_str(self, limit: int = 45) -> str:
        return self.short_help or first_sentence(self.help)

    def get_help_option(self, ctx):
        opt = super().get_help_option(ctx)
        if opt is not None:
            _plain_values([opt])
        return opt
