"""Leases and identities: captures.claimed_by and lease_until (who runs a capture and until
when; a run that dies is reclaimed when its lease ends), a capture's idempotency key becomes
(study_id, device_id, capture_id) so that one device id enrolled in two studies never meets
the other study's captures, and api_tokens.expires_at.

On SQLite the unique constraint is changed by rebuilding the captures table (batch mode); env.py
runs migrations with foreign keys off there, so the rebuild does not cascade into the tables
that reference captures.

Revision ID: 0008
Revises: 0007
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0008"
down_revision = "0007"
branch_labels = None
depends_on = None

TZ = sa.DateTime(timezone=True)


def upgrade() -> None:
    with op.batch_alter_table("captures") as batch:
        batch.add_column(sa.Column("claimed_by", sa.String(64)))
        batch.add_column(sa.Column("lease_until", TZ))
        batch.drop_constraint("uq_captures_device_capture", type_="unique")
        batch.create_unique_constraint("uq_captures_study_device_capture", ["study_id", "device_id", "capture_id"])
    op.create_index("ix_captures_status_received", "captures", ["status", "received_at"])
    op.add_column("api_tokens", sa.Column("expires_at", TZ))
    # A device token made before tokens were bound to a study takes the study its device's
    # captures carry, when they all carry one and the same; the rest must be made again
    # (authentication says how).
    op.execute(
        """
        UPDATE api_tokens SET study_id = (
            SELECT MIN(c.study_id) FROM captures c WHERE c.device_id = api_tokens.device_id
        )
        WHERE role = 'device' AND study_id IS NULL AND device_id IS NOT NULL
          AND (SELECT COUNT(DISTINCT c.study_id) FROM captures c WHERE c.device_id = api_tokens.device_id) = 1
          AND NOT EXISTS (
            SELECT 1 FROM captures c WHERE c.device_id = api_tokens.device_id AND c.study_id IS NULL
          )
        """
    )


def downgrade() -> None:
    with op.batch_alter_table("api_tokens") as batch:
        batch.drop_column("expires_at")
    op.drop_index("ix_captures_status_received", table_name="captures")
    with op.batch_alter_table("captures") as batch:
        batch.drop_constraint("uq_captures_study_device_capture", type_="unique")
        batch.create_unique_constraint("uq_captures_device_capture", ["device_id", "capture_id"])
        batch.drop_column("lease_until")
        batch.drop_column("claimed_by")
