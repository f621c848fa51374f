"""captures.first_response_json and first_response_status: an idempotent retry returns the
first response again, byte for byte, not the capture's current state.

Revision ID: 0003
Revises: 0002
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("captures", sa.Column("first_response_json", sa.JSON()))
    op.add_column("captures", sa.Column("first_response_status", sa.Integer()))


def downgrade() -> None:
    with op.batch_alter_table("captures") as batch:
        batch.drop_column("first_response_status")
        batch.drop_column("first_response_json")
