"""Fencing: only a job's current execution may write to it.

``jobs.attempt`` is the fencing token.  Every write a work-horse makes (metrics, the
finish, a checkpoint) first checks, inside its own transaction, that the row still
carries its attempt and is running; a horse that was declared lost, or orphaned by its
worker, is refused instead of mixing its rows into its replacement's.
"""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from service.core.models import Job


class Superseded(Exception):
    """This execution is no longer the job's current one: it must stop and write nothing."""


def fence(session: Session, job_id: str, attempt: int) -> None:
    """Raises ``Superseded`` unless ``attempt`` is the job's current, running execution.

    On PostgreSQL the row is locked until the transaction ends, so a requeue cannot slip
    in between this check and the writes that follow it; on SQLite the write
    transaction (``BEGIN IMMEDIATE``) already excludes every other writer.
    """
    stmt = select(Job.attempt, Job.status).where(Job.id == job_id)
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update()
    row = session.execute(stmt).first()
    if row is None or row[0] != attempt or row[1] != "running":
        raise Superseded(f"job {job_id} attempt {attempt} is not the current execution")


def is_current(session: Session, job_id: str, attempt: int) -> bool:
    """The same question without a lock, for reads (a checkpoint about to be saved)."""
    row = session.execute(select(Job.attempt, Job.status).where(Job.id == job_id)).first()
    return row is not None and row[0] == attempt and row[1] == "running"
