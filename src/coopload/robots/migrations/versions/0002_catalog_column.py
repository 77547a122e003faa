"""robots.catalog: each robot's JSON catalog entry, computed at registration (issue 18).

Rows stored before it get NULL here; RobotStore computes their entries once as it opens.
A registry made before alembic may have the column already: then nothing is done.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None


def upgrade() -> None:
    columns = {c["name"] for c in sa.inspect(op.get_bind()).get_columns("robots")}
    if "catalog" not in columns:
        op.add_column("robots", sa.Column("catalog", sa.Text, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("robots") as batch:
        batch.drop_column("catalog")
