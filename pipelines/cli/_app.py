"""The Typer application of ``bore`` (``pipelines.cli``'s docstring lists the commands by module).

The root group loads a command's module when the command is looked up (:data:`COMMANDS` says which
module registers which command), so ``bore query`` imports ``query``'s module and nothing of
``ingest``, ``bench`` or ``trolley``; listing the commands (``bore --help``) loads them all."""
from __future__ import annotations

import gc
import importlib
import sys
from collections.abc import MutableMapping

import typer
import typer.main

from analytics.errors import BoreError

from . import version_text
from ._help import BoreGroup

__all__ = ["COMMANDS", "app", "run"]

#: Every command of ``bore`` -> the module (of this package) whose ``register(app)`` adds it, in
#: the order ``bore --help`` lists them (commands, then groups, as Typer lists them).
COMMANDS = {
    "simulate": "simulate", "ingest": "ingest", "refresh": "ingest", "demo": "ingest",
    "query": "query", "runs": "query", "report": "query", "repeatability": "query", "attitude": "query",
    "plan": "plan", "export": "export", "calibrate": "trolley", "simulate-trolley": "trolley",
    "extract": "trolley", "acquire": "trolley", "alerts": "plan", "bench": "bench", "deploy": "deploy",
}

#: The settings of the application, also given to each module's commands (they decide help's looks).
_SETTINGS = dict(add_completion=False, rich_markup_mode=None, pretty_exceptions_enable=False)


def module_commands(module: str) -> dict:
    """The click commands that module ``module`` registers, by name (built as the application's)."""
    holder = typer.Typer(**_SETTINGS)
    importlib.import_module(f"{__package__}.{module}").register(holder)
    return dict(typer.main.get_group(holder).commands)


class _LazyCommands(MutableMapping):
    """The root group's commands: names from :data:`COMMANDS`, each built when first looked up."""

    def __init__(self):
        self._built: dict = {}

    def __getitem__(self, name):
        if name not in self._built:
            if name not in COMMANDS:
                raise KeyError(name)
            for n, cmd in module_commands(COMMANDS[name]).items():
                self._built.setdefault(n, cmd)
        return self._built[name]

    def __setitem__(self, name, cmd):
        self._built[name] = cmd

    def __delitem__(self, name):
        del self._built[name]

    def __contains__(self, name):
        return name in COMMANDS or name in self._built

    def __iter__(self):
        yield from COMMANDS
        yield from (n for n in self._built if n not in COMMANDS)

    def __len__(self):
        return len(COMMANDS) + sum(n not in COMMANDS for n in self._built)


class _BoreGroup(BoreGroup):
    """The root group: commands loaded on demand; a BoreError from any command ends it as
    ``error: ...`` on stderr with exit code 2."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.commands = _LazyCommands()

    def list_commands(self, ctx) -> list[str]:
        return list(self.commands)  # names only: nothing is loaded to list them

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except BoreError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


app = typer.Typer(
    name="bore", cls=_BoreGroup, no_args_is_help=True, **_SETTINGS,
    help=("Bore health monitoring for electromagnetic launchers.\n\n"
          "Typical use: 'bore simulate runs/' (or take real trolley runs), 'bore ingest runs/', "
          "then 'bore query \"SELECT * FROM region_summary\"'. The store is $BORE_STORE or ./bore-store; "
          "every BORE_* variable is described in pipelines/settings.py."),
)


def _version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    pass


def run() -> None:
    """``app`` as the ``bore`` executable runs it (``pipelines.cli.main``)."""
    # A command is a short-lived process that imports a lot (numpy, scipy, numba, SQLAlchemy): the
    # cyclic collector's default threshold (700 allocations) runs it hundreds of times during the
    # imports for nothing. Measured: -0.07 s of a 2 s `bore ingest`. Large arrays are freed by
    # reference counting either way.
    gc.set_threshold(100_000, 50, 100)
    try:
        app(standalone_mode=True)
    except BoreError as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("interrupted", err=True)
        sys.exit(130)
    except Exception as exc:
        from pipelines.settings import get_settings

        if get_settings().debug:
            raise
        typer.echo(f"error: unexpected {type(exc).__name__}: {exc} (set BORE_DEBUG=1 for the traceback)", err=True)
        sys.exit(3)
