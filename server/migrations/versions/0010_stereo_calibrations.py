"""stereo_calibrations: registered stereo rigs (the file `foodvol stereo calibrate` writes), so
unrectified stereo captures can name one and be rectified by the server.

Revision ID: 0010
Revises: 0009
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0010"
down_revision = "0009"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "stereo_calibrations",
        sa.Column("id", sa.String(36), primary_key=True),
        sa.Column("name", sa.String(256)),
        sa.Column("study_id", sa.String(128)),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("calibration", sa.JSON, nullable=False),
    )
    op.create_index("ix_stereo_calibrations_study", "stereo_calibrations", ["study_id"])


def downgrade() -> None:
    op.drop_index("ix_stereo_calibrations_study", table_name="stereo_calibrations")
    op.drop_table("stereo_calibrations")
