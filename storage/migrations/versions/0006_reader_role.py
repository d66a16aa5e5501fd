"""the reader role: ``bore_reader`` with SELECT only on the catalog (PostgreSQL; SQLite has no roles)

Created ``NOLOGIN`` when missing and the migrating role may create roles (superuser or CREATEROLE);
``bore deploy catalog`` gives it its password (``BORE_CATALOG_READER_PASSWORD``). The grants are
``storage.catalog_db.grant_reader``: CONNECT, USAGE on the schema, SELECT on every table now and by
default on later ones.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-18
"""
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    from storage.catalog_db import grant_reader

    grant_reader(op.get_bind())


def downgrade() -> None:
    """Take the grants back (the role itself stays: other catalogs on the server may use it)."""
    bind = op.get_bind()
    if bind.dialect.name != "postgresql":
        return
    from sqlalchemy import text

    from storage.catalog_db import READER_ROLE as r

    bind.execute(text(f"""DO $bore$ BEGIN IF EXISTS (SELECT FROM pg_roles WHERE rolname = '{r}') THEN
        EXECUTE format('ALTER DEFAULT PRIVILEGES IN SCHEMA %I REVOKE SELECT ON TABLES FROM {r}', current_schema());
        EXECUTE format('REVOKE SELECT ON ALL TABLES IN SCHEMA %I FROM {r}', current_schema());
        EXECUTE format('REVOKE USAGE ON SCHEMA %I FROM {r}', current_schema());
        EXECUTE format('REVOKE CONNECT ON DATABASE %I FROM {r}', current_database());
      END IF; END $bore$"""))
