"""jobs.run_key: the identity of what a job computes, so a resubmitted spec skips finished work.

Revision ID: 0002
Revises: 0001
Create Date: 2026-12-20
"""
from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = '0002'
down_revision = '0001'
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('run_key', sa.String(length=64), nullable=True))
    op.create_index('ix_jobs_run_key', 'jobs', ['run_key'], unique=False)


def downgrade() -> None:
    op.drop_index('ix_jobs_run_key', table_name='jobs')
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('run_key')
