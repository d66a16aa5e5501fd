"""``bore``: the command line of the bore health-monitoring service.

Each command is a thin wrapper over one library call (``pipelines.service``, ``sensors.campaign``,
``pipelines.demo``, ``pipelines.bench``...): it parses options, calls, prints.

**Start-up costs only what the command uses** (issue 21). ``bore --version`` imports nothing but
this module (not even typer); the command line itself (``_app``) loads a command's module when that
command is run (``bore query`` never imports the modules, nor the libraries, of ``bore ingest``),
and all of them only to list them (``bore --help``). Heavy libraries are imported inside the
commands. ``tests/test_startup.py`` guards this.

=================  ============================================================================
module             commands
=================  ============================================================================
``ingest``         ``ingest``, ``refresh``, ``demo``
``query``          ``query``, ``runs``, ``report``, ``repeatability``, ``attitude``
``simulate``       ``simulate``
``trolley``        ``calibrate``, ``simulate-trolley``, ``extract``, ``acquire``
``bench``          ``bench accuracy|registration|ingest|extraction|trolley|fleet|campaign``
``export``         ``export``
``plan``           ``plan``, ``alerts``, ``alerts ack``
``deploy``         ``deploy init``, ``deploy rotate``, ``deploy catalog``
=================  ============================================================================

``_app`` builds the Typer application (its command table, ``COMMANDS``, says which module has
which command); help follows click's conventions (``_help``); options are converted without
pydantic where the value is plain (``_coerce``).
"""
from __future__ import annotations

import sys

__all__ = ["app", "main", "version_text"]


def version_text() -> str:
    """``bore X.Y.Z (bore-health, Python 3.11.x)``: the installed package's version."""
    from importlib import metadata

    try:
        v = metadata.version("bore-health")
    except metadata.PackageNotFoundError:
        v = "unknown (not installed)"
    return f"bore {v} (bore-health, Python {sys.version.split()[0]})"


def main() -> None:
    """Entry point: BoreErrors (exit 2) and unexpected errors (exit 3) end as one line on stderr,
    never a traceback (BORE_DEBUG=1 shows it). ``bore --version`` answers without loading typer."""
    if sys.argv[1:] == ["--version"]:
        sys.stdout.write(version_text() + "\n")
        return
    from ._app import run

    run()


def __getattr__(name: str):
    if name == "app":  # the Typer application (tests and CliRunner use it), built on first use
        from ._app import app

        return app
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
