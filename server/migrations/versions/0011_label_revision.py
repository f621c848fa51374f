"""food_label.revision: raised by the database on every change of a label, so the nutrient
lookups' cache (nutrient_db.repository) sees a change whatever the clock of the host that made it.

Revision ID: 0011
Revises: 0010
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0011"
down_revision = "0010"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.add_column("food_label", sa.Column("revision", sa.Integer, nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("food_label") as batch:
        batch.drop_column("revision")
