"""Recordings (several scenes in one project), reviewers' decisions on masks, and segmenter
model versions trained on a project's labels

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25 04:20:00
"""

import sqlalchemy as sa
from alembic import op

revision = "0007"
down_revision = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "recordings",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("project_id", sa.Integer(), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("T_robot_tracker", sa.JSON(), nullable=True),
        sa.Column("T_flange_camera", sa.JSON(), nullable=True),
        sa.Column("table_z", sa.Float(), nullable=True),
        sa.Column("calibration_info", sa.JSON(), nullable=True),
        sa.Column("version", sa.Integer(), server_default="1", nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["project_id"], ["projects.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("recordings", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_recordings_project_id"), ["project_id"], unique=False)
    op.create_table(
        "segmenters",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("project_id", sa.Integer(), nullable=False),
        sa.Column("job_id", sa.Integer(), nullable=True),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("storage_key", sa.String(length=200), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("manifest", sa.JSON(), nullable=False),
        sa.Column("metrics", sa.JSON(), nullable=False),
        sa.Column("curve", sa.JSON(), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], ondelete="SET NULL"),
        sa.ForeignKeyConstraint(["project_id"], ["projects.id"], ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id"),
    )
    with op.batch_alter_table("segmenters", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_segmenters_project_id"), ["project_id"], unique=False)
    for table in ("images", "instances"):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.add_column(sa.Column("recording_id", sa.Integer(), nullable=True))
            batch_op.create_index(batch_op.f(f"ix_{table}_recording_id"), ["recording_id"])
            batch_op.create_foreign_key(
                f"fk_{table}_recording_id",
                "recordings",
                ["recording_id"],
                ["id"],
                ondelete="CASCADE",
            )
    with op.batch_alter_table("masks", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column("review", sa.String(length=20), server_default="pending", nullable=False)
        )
        batch_op.add_column(sa.Column("reviewed_by", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("reviewed_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.create_foreign_key(
            "fk_masks_reviewed_by", "users", ["reviewed_by"], ["id"], ondelete="SET NULL"
        )
    with op.batch_alter_table("planning_sessions", schema=None) as batch_op:
        batch_op.add_column(sa.Column("segmenter_id", sa.Integer(), nullable=True))
        batch_op.create_foreign_key(
            "fk_planning_sessions_segmenter_id",
            "segmenters",
            ["segmenter_id"],
            ["id"],
            ondelete="SET NULL",
        )


def downgrade() -> None:
    with op.batch_alter_table("planning_sessions", schema=None) as batch_op:
        batch_op.drop_constraint("fk_planning_sessions_segmenter_id", type_="foreignkey")
        batch_op.drop_column("segmenter_id")
    with op.batch_alter_table("masks", schema=None) as batch_op:
        batch_op.drop_constraint("fk_masks_reviewed_by", type_="foreignkey")
        batch_op.drop_column("reviewed_at")
        batch_op.drop_column("reviewed_by")
        batch_op.drop_column("review")
    for table in ("instances", "images"):
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.drop_constraint(f"fk_{table}_recording_id", type_="foreignkey")
            batch_op.drop_index(batch_op.f(f"ix_{table}_recording_id"))
            batch_op.drop_column("recording_id")
    with op.batch_alter_table("segmenters", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_segmenters_project_id"))
    op.drop_table("segmenters")
    with op.batch_alter_table("recordings", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_recordings_project_id"))
    op.drop_table("recordings")
