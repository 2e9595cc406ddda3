"""The store's identity, and which worker process and artifact root ran a job.

* ``store_identity``: one row, a random id made when the database is first migrated.
  Queue names and Redis keys carry it, so two deployments sharing one Redis never see
  each other's jobs, and a worker pointed at the wrong database serves nothing of theirs.
  It also records the deployment's artifact root, so a worker writing elsewhere refuses.
* ``jobs.worker_pid``: the work-horse's pid (``jobs.worker`` is now the worker's name);
* ``jobs.artifact_url``: the artifact root the job's checkpoints were really written to.

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-21
"""
from __future__ import annotations

import uuid

import sqlalchemy as sa
from alembic import op

revision = '0003'
down_revision = '0002'
branch_labels = None
depends_on = None


def upgrade() -> None:
    table = op.create_table(
        'store_identity',
        sa.Column('id', sa.String(length=32), nullable=False),
        sa.Column('artifact_url', sa.Text(), nullable=True),
        sa.Column('created_at', sa.DateTime(), nullable=False, server_default=sa.func.current_timestamp()),
        sa.PrimaryKeyConstraint('id'),
    )
    op.bulk_insert(table, [{'id': uuid.uuid4().hex, 'artifact_url': None}])
    with op.batch_alter_table('jobs') as batch:
        batch.add_column(sa.Column('worker_pid', sa.Integer(), nullable=True))
        batch.add_column(sa.Column('artifact_url', sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table('jobs') as batch:
        batch.drop_column('artifact_url')
        batch.drop_column('worker_pid')
    op.drop_table('store_identity')
