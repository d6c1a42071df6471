"""The recordings table: one row per upload, keyed by content sha256.

Revision ID: 0001_recordings
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001_recordings"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "recordings",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("task", sa.String(128), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("kind", sa.String(16), nullable=True),
        sa.Column("device", sa.String(128), nullable=True),
        sa.Column("frames", sa.Integer, nullable=True),
        sa.Column("duration_s", sa.Float, nullable=True),
        sa.Column("error", sa.Text, nullable=True),
        sa.Column("original_name", sa.String(512), nullable=False),
        sa.Column("raw_path", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("status IN ('accepted', 'rejected')", name="ck_recordings_status"),
    )
    op.create_index("ix_recordings_task", "recordings", ["task"])
    op.create_index("ix_recordings_status", "recordings", ["status"])


def downgrade() -> None:
    op.drop_index("ix_recordings_status", table_name="recordings")
    op.drop_index("ix_recordings_task", table_name="recordings")
    op.drop_table("recordings")
