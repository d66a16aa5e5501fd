"""PLACEHOLDER for the catalog engineer's migration 0004 (branch i-catalog), so that 0005 (alert
notes) applies on this branch alone. It changes nothing. DELETE THIS FILE when merging i-catalog,
whose own 0004 takes its place (two files with revision "0004" are an Alembic error).

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-15
"""
revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    pass


def downgrade() -> None:
    pass
