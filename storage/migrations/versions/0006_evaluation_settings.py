"""The evaluations table records the settings its trials ran with: the planning rate, the
controller and the environment. Rows written before this revision keep NULL (not recorded).

Revision ID: 0006_evaluation_settings
Revises: 0005_best_runs
"""

import sqlalchemy as sa
from alembic import op

revision = "0006_evaluation_settings"
down_revision = "0005_best_runs"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("evaluations") as batch:
        batch.add_column(sa.Column("settings", sa.JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("evaluations") as batch:
        batch.drop_column("settings")
