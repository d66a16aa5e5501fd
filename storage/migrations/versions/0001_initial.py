"""initial catalog: launchers, campaigns, inspection runs, thresholds, alerts

Revision ID: 0001
Revises:
Create Date: 2026-12-14
"""
import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    op.create_table(
        "launchers",
        sa.Column("launcher_id", sa.String(200), primary_key=True),
        sa.Column("first_seen_at", TS, nullable=False),
        sa.Column("notes", sa.Text()),
    )
    op.create_table(
        "campaigns",
        sa.Column("campaign_id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("launcher_id", sa.String(200), sa.ForeignKey("launchers.launcher_id"), nullable=False),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("first_run_at", TS),
        sa.Column("last_run_at", TS),
        sa.UniqueConstraint("launcher_id", "name"),
    )
    op.create_table(
        "inspection_runs",
        sa.Column("run_id", sa.String(200), primary_key=True),
        sa.Column("launcher_id", sa.String(200), sa.ForeignKey("launchers.launcher_id")),
        sa.Column("campaign_id", sa.Integer(), sa.ForeignKey("campaigns.campaign_id")),
        sa.Column("shot_count", sa.Integer()),
        sa.Column("source_path", sa.Text(), nullable=False),
        sa.Column("status", sa.String(20), nullable=False),
        sa.Column("reason", sa.Text()),
        sa.Column("config_hash", sa.String(64)),
        sa.Column("received_at", TS, nullable=False),
        sa.Column("started_at", TS),
        sa.Column("finished_at", TS),
        sa.Column("duration_s", sa.Float()),
        sa.Column("timings_s", sa.JSON()),
        sa.Column("n_frames", sa.Integer()),
        sa.Column("n_frames_skipped", sa.Integer()),
        sa.Column("rms_median_um", sa.Float()),
        sa.Column("store_path", sa.Text()),
        sa.Column("attempts", sa.Integer(), nullable=False, server_default="0"),
        sa.Column("front_end", sa.String(20)),
    )
    op.create_index("ix_inspection_runs_status", "inspection_runs", ["status"])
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
    op.create_table(
        "alerts",
        sa.Column("alert_id", sa.Integer(), primary_key=True, autoincrement=True),
        sa.Column("launcher_id", sa.String(200), nullable=False),
        sa.Column("run_id", sa.String(200)),
        sa.Column("region", sa.String(100), nullable=False),
        sa.Column("metric", sa.String(50), nullable=False),
        sa.Column("level", sa.String(20), nullable=False),
        sa.Column("value", sa.Float(), nullable=False),
        sa.Column("limit_value", sa.Float(), nullable=False),
        sa.Column("message", sa.Text(), nullable=False),
        sa.Column("raised_at", TS, nullable=False),
        sa.Column("acknowledged_at", TS),
        sa.Column("acknowledged_by", sa.String(200)),
        sa.Column("cleared_at", TS),
    )
    op.create_index("ix_alerts_launcher_id", "alerts", ["launcher_id"])


def downgrade() -> None:
    for name in ("alerts", "thresholds", "inspection_runs", "campaigns", "launchers"):
        op.drop_table(name)
