"""64-bit dataset seeds and ground-truth ids (seeds are 0 .. 2^63-1; COCO ids are 64-bit)

Released: never edit; add a new revision instead.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-24 23:41:45.177291
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.alter_column(
            "seed", existing_type=sa.INTEGER(), type_=sa.BigInteger(), existing_nullable=False
        )

    with op.batch_alter_table("gt_masks", schema=None) as batch_op:
        batch_op.alter_column(
            "external_id", existing_type=sa.INTEGER(), type_=sa.BigInteger(), existing_nullable=True
        )


def downgrade() -> None:
    with op.batch_alter_table("gt_masks", schema=None) as batch_op:
        batch_op.alter_column(
            "external_id", existing_type=sa.BigInteger(), type_=sa.INTEGER(), existing_nullable=True
        )

    with op.batch_alter_table("datasets", schema=None) as batch_op:
        batch_op.alter_column(
            "seed", existing_type=sa.BigInteger(), type_=sa.INTEGER(), existing_nullable=False
        )
