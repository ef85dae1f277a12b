"""Observations as the cell sees them: what a step's mask, photo or point cloud showed

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-25 02:05:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0006"
down_revision = "0005"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("planning_steps", schema=None) as batch_op:
        batch_op.add_column(sa.Column("observation", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("planning_steps", schema=None) as batch_op:
        batch_op.drop_column("observation")
