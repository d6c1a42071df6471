"""The datasets table: one row per built Parquet dataset.

Revision ID: 0002_datasets
Revises: 0001_recordings
"""

import sqlalchemy as sa
from alembic import op

revision = "0002_datasets"
down_revision = "0001_recordings"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "datasets",
        sa.Column("id", sa.String(128), primary_key=True),
        sa.Column("task", sa.String(128), nullable=False),
        sa.Column("path", sa.Text, nullable=False),
        sa.Column("episodes", sa.Integer, nullable=False),
        sa.Column("frames", sa.Integer, nullable=False),
        sa.Column("recording_ids", sa.JSON, nullable=False),
        sa.Column("stage_keys", sa.JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_datasets_task", "datasets", ["task"])


def downgrade() -> None:
    op.drop_index("ix_datasets_task", table_name="datasets")
    op.drop_table("datasets")
