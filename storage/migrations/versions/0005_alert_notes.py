"""alerts: the note of an acknowledgement (``bore alerts ack ID --note ...``); who and when were
there already (``acknowledged_by``, ``acknowledged_at``)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-15
"""
import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("alerts") as batch:
        batch.add_column(sa.Column("acknowledged_note", sa.Text()))


def downgrade() -> None:
    with op.batch_alter_table("alerts") as batch:
        batch.drop_column("acknowledged_note")
