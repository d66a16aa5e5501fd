"""``bore deploy init``, ``bore deploy rotate``, ``bore deploy catalog``: the compose deployment's
secrets (``pipelines.deploy``, standard library only) and the catalog's roles (``storage.catalog_db``)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from ._help import BoreCommand, BoreGroup
from ._output import fail

deploy_app = typer.Typer(cls=BoreGroup, no_args_is_help=True,
                         help="The compose deployment: write its secrets, rotate one, set up the catalog's roles.")


def _run(fn, *args):
    from pipelines.deploy import DeployError

    try:
        for line in fn(*args):
            typer.echo(line)
    except (DeployError, OSError) as exc:
        fail(str(exc))


@deploy_app.command("init", cls=BoreCommand)
def init(
    dir: Path = typer.Option(Path("."), "--dir", help="The folder of docker-compose.yml (default: here)."),
    hostname: Optional[str] = typer.Option(None, help="The proxy's host name, added to the self-signed certificate."),
    cert: Optional[Path] = typer.Option(None, metavar="FILE", help="The proxy's TLS certificate (PEM), with --key; "
                                                                   "default: a self-signed one."),
    key: Optional[Path] = typer.Option(None, metavar="FILE", help="The private key of --cert (PEM)."),
):
    """Write .env (mode 0600) with fresh random passwords and keys, and deploy/secrets/.

    deploy/secrets/ holds the proxy's htpasswd and TLS certificate. What exists is kept: an existing
    .env is never overwritten (only variables it lacks are added). Same as 'make deploy-init'."""
    from pipelines.deploy import init as _init

    _run(_init, dir, hostname, cert, key)


@deploy_app.command("rotate", cls=BoreCommand)
def rotate(
    name: str = typer.Argument(..., metavar="NAME", help="The secret, e.g. BORE_PG_READER_PASSWORD (docs/security.md "
                                                         "lists them)."),
    dir: Path = typer.Option(Path("."), "--dir", help="The folder of docker-compose.yml and .env (default: here)."),
):
    """Replace one secret of .env with a new random value and print the command that applies it."""
    from pipelines.deploy import rotate as _rotate

    _run(_rotate, dir, name)


@deploy_app.command("catalog", cls=BoreCommand)
def catalog():
    """Migrate the run catalog ($BORE_CATALOG_URL) and let its reader role log in.

    Opens the catalog with the writer's credentials (migrations included: they create the role
    bore_reader with SELECT only), then sets bore_reader's password to $BORE_CATALOG_READER_PASSWORD.
    The deployment's one-shot 'catalog' service runs it at every 'docker compose up'."""
    from storage.catalog import Catalog
    from storage.catalog_db import READER_ROLE, set_reader_password

    from ._common import require_writer, settings

    s = settings()
    require_writer("bore deploy catalog")
    if not s.catalog_url or not s.catalog_url.startswith("postgresql"):
        fail("BORE_CATALOG_URL: expected the PostgreSQL catalog's URL (postgresql+psycopg://...), "
             f"got {'nothing' if not s.catalog_url else s.catalog_url.split(':')[0] + ':...'}")
    if not s.catalog_reader_password:
        fail("BORE_CATALOG_READER_PASSWORD: expected the reader's password (from .env), got nothing")
    cat = Catalog(s.catalog_url, mark_interrupted=False)
    try:
        set_reader_password(cat.engine, s.catalog_reader_password)
    finally:
        cat.close()
    typer.echo(f"catalog {cat.engine.url.render_as_string(hide_password=True)}: at head; role {READER_ROLE} may "
               "log in and read it")


def register(app: typer.Typer) -> None:
    app.add_typer(deploy_app, name="deploy")
