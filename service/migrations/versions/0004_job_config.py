"""jobs.config: the job's resolved library configuration, fixed when it is planned.

The row then carries the whole run contract (``run_spec`` is ``casrl.RunSpec.model_dump()``,
``config`` the ``casrl.Config`` it resolves to), so results read planned episodes and grids
from the row instead of resolving configurations again.  NULL for older rows.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = '0004'
down_revision = '0003'
branch_labels = None
depends_on = None

JSON = sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql")


def upgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('config', JSON, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('config')
