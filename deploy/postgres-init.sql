-- The run catalog lives in its own database next to Dagster's (both use an alembic_version table).
CREATE DATABASE bore_catalog OWNER bore;
