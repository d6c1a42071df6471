"""The best_runs table: append-only history of the best policy per task.

Revision ID: 0005_best_runs
Revises: 0004_evaluations
"""

import sqlalchemy as sa
from alembic import op

revision = "0005_best_runs"
down_revision = "0004_evaluations"
branch_labels = None
depends_on = None


def upgrade() -> None:
    op.create_table(
        "best_runs",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("task", sa.String(128), nullable=False),
        sa.Column("run_id", sa.String(64), nullable=False),
        sa.Column("success_rate", sa.Float, nullable=False),
        sa.Column("evaluation_ids", sa.JSON, nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
    )
    op.create_index("ix_best_runs_task", "best_runs", ["task"])


def downgrade() -> None:
    op.drop_index("ix_best_runs_task", table_name="best_runs")
    op.drop_table("best_runs")
