"""The robots and store_generation tables, as every version before alembic made them (no catalog column).

A registry made before alembic already has them: they are kept as they are (its rows are kept).

Revision ID: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    have = sa.inspect(op.get_bind())
    if not have.has_table("robots"):
        op.create_table(
            "robots",
            sa.Column("name", sa.String(64), primary_key=True),
            sa.Column("format", sa.String(8), nullable=False),
            sa.Column("description", sa.Text, nullable=False),
            sa.Column("end_effector", sa.String(256), nullable=False),
            sa.Column("locked_joints", sa.Text, nullable=False),  # JSON object
            sa.Column("torque_limit", sa.Text, nullable=True),  # JSON list or NULL
            sa.Column("flange_offset", sa.Text, nullable=True),  # JSON list of 7 or NULL
            sa.Column("created_at", sa.Float, nullable=False),  # UNIX time [s]
        )
    if not have.has_table("store_generation"):
        op.create_table("store_generation", sa.Column("id", sa.Integer, primary_key=True),
                        sa.Column("generation", sa.Integer, nullable=False))
    bind = op.get_bind()
    if bind.execute(sa.text("SELECT count(*) FROM store_generation")).scalar_one() == 0:
        bind.execute(sa.text("INSERT INTO store_generation (id, generation) VALUES (1, 0)"))


def downgrade() -> None:
    op.drop_table("store_generation")
    op.drop_table("robots")
