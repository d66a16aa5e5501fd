"""``bore``: the command line of the bore health-monitoring service.

Each command is a thin wrapper over one library call (``pipelines.service``, ``sensors.campaign``,
``pipelines.demo``, ``pipelines.bench``...): it parses options, calls, prints. Heavy libraries are
imported inside the commands, so ``bore --help`` and ``bore query`` start fast.

=================  ============================================================================
module             commands
=================  ============================================================================
``ingest``         ``ingest``, ``refresh``, ``demo``
``query``          ``query``, ``runs``, ``report``, ``repeatability``, ``attitude``
``simulate``       ``simulate``
``trolley``        ``calibrate``, ``simulate-trolley``, ``extract``, ``acquire``
``bench``          ``bench accuracy|registration|ingest|extraction|trolley|fleet``
``export``         ``export``
``plan``           ``plan``, ``alerts``, ``alerts ack``
``deploy``         ``deploy init``, ``deploy rotate``, ``deploy catalog``
=================  ============================================================================

Help follows click's conventions (``_help.BoreCommand``); ``bore --version`` prints the version.
"""
from __future__ import annotations

import gc
import sys

import typer

from analytics.errors import BoreError

from ._help import BoreGroup


class _BoreGroup(BoreGroup):
    """A BoreError from any command ends it as ``error: ...`` on stderr with exit code 2."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except BoreError as exc:
            typer.echo(f"error: {exc}", err=True)
            raise typer.Exit(2) from None


app = typer.Typer(
    name="bore", cls=_BoreGroup, no_args_is_help=True, add_completion=False, rich_markup_mode=None,
    pretty_exceptions_enable=False,
    help=("Bore health monitoring for electromagnetic launchers.\n\n"
          "Typical use: 'bore simulate runs/' (or take real trolley runs), 'bore ingest runs/', "
          "then 'bore query \"SELECT * FROM region_summary\"'. The store is $BORE_STORE or ./bore-store; "
          "every BORE_* variable is described in pipelines/settings.py."),
)


def version_text() -> str:
    """``bore X.Y.Z (bore-health, Python 3.11.x)``: the installed package's version."""
    from importlib import metadata

    try:
        v = metadata.version("bore-health")
    except metadata.PackageNotFoundError:
        v = "unknown (not installed)"
    return f"bore {v} (bore-health, Python {sys.version.split()[0]})"


def _version(value: bool) -> None:
    if value:
        typer.echo(version_text())
        raise typer.Exit()


@app.callback()
def _root(version: bool = typer.Option(False, "--version", callback=_version, is_eager=True,
                                       help="Print the version and exit.")) -> None:
    pass


from . import bench, deploy, export, ingest, plan, query, simulate, trolley  # noqa: E402  (each registers its commands on app)

for _module in (simulate, ingest, query, plan, export, trolley, bench, deploy):
    _module.register(app)


def main() -> None:
    """Entry point: BoreErrors (exit 2) and unexpected errors (exit 3) end as one line on stderr,
    never a traceback (BORE_DEBUG=1 shows it)."""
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
