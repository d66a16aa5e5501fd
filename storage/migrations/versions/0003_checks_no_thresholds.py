"""catalog stores alerts, it does not evaluate them: drop the thresholds table and the alerts it raised;
inspection runs get the verdicts of their checks (JSON ``checks``)

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-14
"""
import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    alerts = sa.table("alerts", sa.column("source", sa.String))
    op.execute(alerts.delete().where(alerts.c.source == "thresholds"))  # a bound parameter
    op.drop_table("thresholds")
    with op.batch_alter_table("alerts") as batch:
        batch.alter_column("source", existing_type=sa.String(20), existing_nullable=False, server_default="limits")
    with op.batch_alter_table("inspection_runs") as batch:
        batch.add_column(sa.Column("checks", sa.JSON()))


def downgrade() -> None:
    with op.batch_alter_table("inspection_runs") as batch:
        batch.drop_column("checks")
    with op.batch_alter_table("alerts") as batch:
        batch.alter_column("source", existing_type=sa.String(20), existing_nullable=False,
                           server_default="thresholds")
    op.create_table(
        "thresholds",
        sa.Column("threshold_id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("launcher_id", sa.String(200), nullable=False),
        sa.Column("region", sa.String(100), nullable=False),
        sa.Column("metric", sa.String(50), nullable=False),
        sa.Column("level", sa.String(20), nullable=False),
        sa.Column("direction", sa.String(10), nullable=False),
        sa.Column("limit_value", sa.Float(), nullable=False),
        sa.Column("created_at", TS, nullable=False),
        sa.UniqueConstraint("launcher_id", "region", "metric", "level"),
    )
