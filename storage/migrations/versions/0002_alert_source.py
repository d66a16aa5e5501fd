"""alerts: where an alert comes from (the store's limits evaluation or catalog thresholds), its kind,
the run that raised it and the latest shot count, so the store's alerts can be mirrored

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-14
"""
import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("alerts") as batch:
        batch.add_column(sa.Column("source", sa.String(20), nullable=False, server_default="thresholds"))
        batch.add_column(sa.Column("kind", sa.String(20)))
        batch.add_column(sa.Column("raised_run_id", sa.String(200)))
        batch.add_column(sa.Column("shot_count", sa.Integer()))
        batch.add_column(sa.Column("cleared_run_id", sa.String(200)))


def downgrade() -> None:
    with op.batch_alter_table("alerts") as batch:
        for col in ("cleared_run_id", "shot_count", "raised_run_id", "kind", "source"):
            batch.drop_column(col)
