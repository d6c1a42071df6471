"""The evaluations table: one row per evaluation of a policy on the simulated robot.

Revision ID: 0004_evaluations
Revises: 0003_training_runs
"""

import sqlalchemy as sa
from alembic import op

revision = "0004_evaluations"
down_revision = "0003_training_runs"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "evaluations",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("run_id", sa.String(64), nullable=False),
        sa.Column("policy", sa.String(32), nullable=False),
        sa.Column("task", sa.String(128), nullable=False),
        sa.Column("condition", sa.String(64), nullable=False),
        sa.Column("seeds", sa.JSON, nullable=False),
        sa.Column("trials_detail", sa.JSON, nullable=False),
        sa.Column("trials", sa.Integer, nullable=False),
        sa.Column("successes", sa.Integer, nullable=False),
        sa.Column("success_rate", sa.Float, nullable=False),
        sa.Column("ci_low", sa.Float, nullable=False),
        sa.Column("ci_high", sa.Float, nullable=False),
        sa.Column("failures", sa.JSON, nullable=False),
        sa.Column("out_dir", sa.Text, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_evaluations_run_id", "evaluations", ["run_id"])
    op.create_index("ix_evaluations_task", "evaluations", ["task"])


def downgrade() -> None:
    op.drop_index("ix_evaluations_task", table_name="evaluations")
    op.drop_index("ix_evaluations_run_id", table_name="evaluations")
    op.drop_table("evaluations")
