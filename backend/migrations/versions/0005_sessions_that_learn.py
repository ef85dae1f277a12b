"""Sessions that learn: a session's status and the observations sent with it; a step's
estimate, the action that ran before it and why it holds

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-25 01:40:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0005"
down_revision = "0004"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("planning_sessions", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("status", sa.String(length=20), server_default="active", nullable=False)
        )
        batch_op.add_column(sa.Column("prior_observations", sa.JSON(), nullable=True))
    with op.batch_alter_table("planning_steps", schema=None) as batch_op:
        batch_op.add_column(sa.Column("estimate", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("executed_action", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("hold_reason", sa.String(length=300), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("planning_steps", schema=None) as batch_op:
        batch_op.drop_column("hold_reason")
        batch_op.drop_column("executed_action")
        batch_op.drop_column("estimate")
    with op.batch_alter_table("planning_sessions", schema=None) as batch_op:
        batch_op.drop_column("prior_observations")
        batch_op.drop_column("status")
