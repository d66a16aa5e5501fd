"""Alembic environment. Migrations are applied programmatically by ``storage.catalog.upgrade`` on the
connection it passes in ``config.attributes['connection']``. ``alembic`` run by hand takes the
database URL from its config: ``alembic -x url=postgresql+psycopg://... upgrade head``, else the
``sqlalchemy.url`` option (never from the environment)."""
from alembic import context

from storage.catalog_models import Base

target_metadata = Base.metadata


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()


connection = context.config.attributes.get("connection")
if connection is None:
    from sqlalchemy import create_engine

    url = context.get_x_argument(as_dictionary=True).get("url") or context.config.get_main_option("sqlalchemy.url")
    if not url:
        raise SystemExit("storage/migrations: give the catalog's database URL: alembic -x url=... "
                         "(or sqlalchemy.url in alembic.ini)")
    with create_engine(url).begin() as connection:
        _run(connection)
else:
    _run(connection)
