"""The archive of superseded rows, and who wrote each row.

A retry whose replayed episodes compute other values than the stored ones (another kind
of host rounds differently) mends the job's record instead of joining two runs
(``service.core.mending``):

* ``superseded_metrics``, ``superseded_episodes``: the stored rows a diverged replay
  replaced, moved here from the first differing episode on, with ``mend_id`` (one per
  mend), the attempt that wrote them, the attempt that replaced them and when;
* ``metrics.attempt``, ``episodes.attempt``: the execution that wrote the row (NULL for
  older rows and for rows imported, adopted or written unfenced);
* ``jobs.superseded_rows``: how many of the job's metric rows were moved, recounted at
  every mend.

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-24
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op
from sqlalchemy.dialects import postgresql

revision = '0005'
down_revision = '0004'
branch_labels = None
depends_on = None

JSON = sa.JSON().with_variant(postgresql.JSONB(astext_type=sa.Text()), "postgresql")
BigId = sa.BigInteger().with_variant(sa.Integer(), 'sqlite')


def _archive_columns() -> list[sa.Column]:
    """The columns both archive tables share, in their order."""
    return [
        sa.Column('id', BigId, autoincrement=True, nullable=False),
        sa.Column('job_id', sa.String(length=40), nullable=False),
        sa.Column('mend_id', sa.String(length=32), nullable=False),
        sa.Column('phase', sa.String(length=16), nullable=False),
        sa.Column('episode', sa.Integer(), nullable=False),
        sa.Column('cell', sa.String(length=64), nullable=False),
    ]


def _provenance() -> list[sa.Column]:
    return [
        sa.Column('attempt', sa.Integer(), nullable=True),
        sa.Column('superseded_by', sa.Integer(), nullable=True),
        sa.Column('superseded_at', sa.DateTime(), nullable=False),
    ]


def upgrade() -> None:
    op.create_table(
        'superseded_episodes',
        *_archive_columns(),
        sa.Column('params', JSON, nullable=False),
        sa.Column('created_at', sa.DateTime(), nullable=True),
        *_provenance(),
        sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id'),
        sa.UniqueConstraint('job_id', 'mend_id', 'phase', 'episode', 'cell', name='uq_superseded_episodes_key'),
    )
    op.create_table(
        'superseded_metrics',
        *_archive_columns(),
        sa.Column('name', sa.String(length=64), nullable=False),
        sa.Column('value', sa.Float(), nullable=True),
        *_provenance(),
        sa.ForeignKeyConstraint(['job_id'], ['jobs.id'], ondelete='CASCADE'),
        sa.PrimaryKeyConstraint('id'),
        sa.UniqueConstraint('job_id', 'mend_id', 'phase', 'episode', 'cell', 'name', name='uq_superseded_metrics_key'),
    )
    # plain ADD COLUMNs (nullable, or with a constant default): no table copy, even on SQLite
    with op.batch_alter_table('metrics') as batch:
        batch.add_column(sa.Column('attempt', sa.Integer(), nullable=True))
    with op.batch_alter_table('episodes') as batch:
        batch.add_column(sa.Column('attempt', sa.Integer(), nullable=True))
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('superseded_rows', sa.Integer(), nullable=False, server_default='0'))


def downgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('superseded_rows')
    with op.batch_alter_table('episodes') as batch:
        batch.drop_column('attempt')
    with op.batch_alter_table('metrics') as batch:
        batch.drop_column('attempt')
    op.drop_table('superseded_metrics')
    op.drop_table('superseded_episodes')
