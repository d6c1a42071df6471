"""The studies and study_points tables: a study (data efficiency, ablation, conditions) and the
points it trains and evaluates, each point pointing at its training run and evaluation.

Revision ID: 0007_studies
Revises: 0006_evaluation_settings
"""

import sqlalchemy as sa
from alembic import op

revision = "0007_studies"
down_revision = "0006_evaluation_settings"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.String(128), primary_key=True),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("task", sa.String(128), nullable=False),
        sa.Column("params", sa.JSON, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("out_dir", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "status IN ('running', 'completed', 'failed')", name="ck_studies_status"
        ),
    )
    op.create_table(
        "study_points",
        sa.Column("study_id", sa.String(128), sa.ForeignKey("studies.id"), primary_key=True),
        sa.Column("name", sa.String(256), primary_key=True),
        sa.Column("key", sa.String(64), nullable=False),
        sa.Column("group", sa.String(64), nullable=False),
        sa.Column("label", sa.String(128), nullable=False),
        sa.Column("x", sa.Float, nullable=True),
        sa.Column("seed", sa.Integer, nullable=True),
        sa.Column("dataset_id", sa.String(128), nullable=True),
        sa.Column("run_id", sa.String(64), nullable=False),
        sa.Column("evaluation_id", sa.String(64), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_study_points_key", "study_points", ["key"])


def downgrade() -> None:
    op.drop_index("ix_study_points_key", table_name="study_points")
    op.drop_table("study_points")
    op.drop_table("studies")
