"""inspection runs keep their status apart from their latest attempt (last_attempt_*: a refused
re-ingest of a stored run leaves it 'ingested'), and an attempt in progress has an owner and a lease
(an ingest that died is marked 'interrupted' by the next command)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-20
"""
import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None

TS = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("inspection_runs") as batch:
        batch.add_column(sa.Column("last_attempt_status", sa.String(20)))
        batch.add_column(sa.Column("last_attempt_reason", sa.Text()))
        batch.add_column(sa.Column("last_attempt_started_at", TS))
        batch.add_column(sa.Column("last_attempt_finished_at", TS))
        batch.add_column(sa.Column("owner", sa.String(300)))
        batch.add_column(sa.Column("lease_expires_at", TS))
        batch.create_index("ix_inspection_runs_last_attempt_status", ["last_attempt_status"])
    runs = sa.table("inspection_runs", sa.column("status", sa.String), sa.column("reason", sa.Text),
                    sa.column("started_at", TS), sa.column("finished_at", TS),
                    sa.column("last_attempt_status", sa.String), sa.column("last_attempt_reason", sa.Text),
                    sa.column("last_attempt_started_at", TS), sa.column("last_attempt_finished_at", TS))
    # the latest attempt of an existing run is what its status says; a run 'processing' from before has
    # no owner and no lease, so the next command marks it interrupted
    op.execute(runs.update().where(runs.c.status.in_(["processing", "ingested", "failed"])).values(
        last_attempt_status=runs.c.status, last_attempt_reason=runs.c.reason,
        last_attempt_started_at=runs.c.started_at, last_attempt_finished_at=runs.c.finished_at))


def downgrade() -> None:
    with op.batch_alter_table("inspection_runs") as batch:
        batch.drop_index("ix_inspection_runs_last_attempt_status")
        for name in ("lease_expires_at", "owner", "last_attempt_finished_at", "last_attempt_started_at",
                     "last_attempt_reason", "last_attempt_status"):
            batch.drop_column(name)
