"""Alembic environment: migrations are applied programmatically by ``storage.catalog.upgrade`` on the
connection it passes in ``config.attributes['connection']``."""
from alembic import context

from storage.catalog import Base

target_metadata = Base.metadata
connection = context.config.attributes.get("connection")
if connection is None:  # `alembic` run by hand: take the URL from the config / $BORE_CATALOG_URL
    from sqlalchemy import create_engine

    from storage.catalog import default_catalog_url

    url = context.config.get_main_option("sqlalchemy.url") or default_catalog_url()
    with create_engine(url).begin() as connection:
        context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
        with context.begin_transaction():
            context.run_migrations()
else:
    context.configure(connection=connection, target_metadata=target_metadata, render_as_batch=True)
    with context.begin_transaction():
        context.run_migrations()
