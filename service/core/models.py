"""The durable record of everything: experiments, jobs, per-episode metrics, events.

The database is the source of truth; Redis only carries job ids to workers.  A job row
holds its whole life (status, attempt, heartbeat, error), so the API, the reapers and
the CLI agree without asking Redis anything.

Metric rows are keyed by ``(job, phase, episode, cell, name)``: a resumed run replays
the episode that was in flight when its worker died, and the unique key turns that
replay into a no-op.  ``cell`` is ``''`` (never NULL) for records without a grid cell,
because NULLs are distinct in a unique index on both databases.

A replay that computes other values (a retry on a host whose math kernels round
differently) does not leave the job's record joined from two runs: the stored rows from
the first differing episode on move to ``superseded_metrics`` / ``superseded_episodes``
(``service.core.mending``), so the live tables hold one run's history and no stored
value is ever lost.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from sqlalchemy import (
    BigInteger,
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

from service.core.types import JSONType, UTCDateTime, utcnow

#: an autoincrementing 64-bit key on PostgreSQL; SQLite only autoincrements INTEGER keys
BigId = BigInteger().with_variant(Integer(), "sqlite")

JOB_STATUSES = ("queued", "running", "finished", "failed", "cancelled")
ACTIVE_STATUSES = ("queued", "running")
TERMINAL_STATUSES = ("finished", "failed", "cancelled")


class Base(DeclarativeBase):
    pass


class Experiment(Base):
    __tablename__ = "experiments"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    spec: Mapped[dict[str, Any]] = mapped_column(JSONType)
    spec_hash: Mapped[str] = mapped_column(String(64))
    idempotency_key: Mapped[str | None] = mapped_column(String(200), unique=True, nullable=True)
    priority: Mapped[str] = mapped_column(String(8), default="normal")
    job_count: Mapped[int] = mapped_column(Integer)
    #: the last event sequence number handed out; the row lock orders events per experiment
    event_seq: Mapped[int] = mapped_column(BigInteger, default=0)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, index=True)


class Job(Base):
    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("experiment_id", "env", "method", "seed", name="uq_jobs_key"),
        Index("ix_jobs_status_heartbeat", "status", "heartbeat_at"),
        Index("ix_jobs_experiment_method", "experiment_id", "method"),
        Index("ix_jobs_run_key", "run_key"),
    )

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(400))
    env: Mapped[str] = mapped_column(String(64))
    method: Mapped[str] = mapped_column(String(64))
    seed: Mapped[int] = mapped_column(BigInteger)
    #: the job's contract: ``casrl.RunSpec.model_dump()`` ...
    run_spec: Mapped[dict[str, Any]] = mapped_column(JSONType)
    #: ... and the ``casrl.Config`` it resolved to when planned (NULL for older rows)
    config: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    #: what the job computes, fixed when it is planned: sha256 of its RunSpec (less device and
    #: threads) and its resolved configuration (see service.identity); NULL for older rows
    run_key: Mapped[str | None] = mapped_column(String(64), nullable=True)
    queue: Mapped[str] = mapped_column(String(64))
    timeout_s: Mapped[int] = mapped_column(Integer)
    status: Mapped[str] = mapped_column(String(16), default="queued")
    #: which execution this is; a worker acts only while the row still carries its attempt
    attempt: Mapped[int] = mapped_column(Integer, default=1)
    max_attempts: Mapped[int] = mapped_column(Integer, default=3)
    lost_count: Mapped[int] = mapped_column(Integer, default=0)
    episodes_done: Mapped[int] = mapped_column(Integer, default=0)
    episodes_total: Mapped[int | None] = mapped_column(Integer, nullable=True)
    current_phase: Mapped[str | None] = mapped_column(String(16), nullable=True)
    current_episode: Mapped[int | None] = mapped_column(Integer, nullable=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    #: the worker's name (``casrl worker --name``) and its work-horse's pid
    worker: Mapped[str | None] = mapped_column(String(200), nullable=True)
    worker_pid: Mapped[int | None] = mapped_column(Integer, nullable=True)
    #: the artifact root this job's checkpoints were really written to
    artifact_url: Mapped[str | None] = mapped_column(Text, nullable=True)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    enqueued_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    finished_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    error: Mapped[str | None] = mapped_column(Text, nullable=True)
    traceback: Mapped[str | None] = mapped_column(Text, nullable=True)
    summary: Mapped[dict[str, Any] | None] = mapped_column(JSONType, nullable=True)
    #: metric rows of this job moved to ``superseded_metrics``, recounted at every mend (migration 0005)
    superseded_rows: Mapped[int] = mapped_column(Integer, default=0, server_default="0")


class StoreIdentity(Base):
    """One row: the id that namespaces this store's queues and Redis keys (migration 0003)."""

    __tablename__ = "store_identity"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    artifact_url: Mapped[str | None] = mapped_column(Text, nullable=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Episode(Base):
    """One finished episode's context parameters (the metrics hang off the same key)."""

    __tablename__ = "episodes"
    __table_args__ = (UniqueConstraint("job_id", "phase", "episode", "cell", name="uq_episodes_key"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    phase: Mapped[str] = mapped_column(String(16))
    episode: Mapped[int] = mapped_column(Integer)
    cell: Mapped[str] = mapped_column(String(64), default="")
    params: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    #: the execution that wrote the row (NULL: written unfenced, imported, adopted, or older)
    attempt: Mapped[int | None] = mapped_column(Integer, nullable=True)


class Metric(Base):
    __tablename__ = "metrics"
    __table_args__ = (
        UniqueConstraint("job_id", "phase", "episode", "cell", "name", name="uq_metrics_key"),
        Index("ix_metrics_job_name", "job_id", "name"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    phase: Mapped[str] = mapped_column(String(16))
    episode: Mapped[int] = mapped_column(Integer)
    cell: Mapped[str] = mapped_column(String(64), default="")
    name: Mapped[str] = mapped_column(String(64))
    #: NULL for a non-finite value (SQLite cannot store NaN; JSON cannot carry it)
    value: Mapped[float | None] = mapped_column(Float, nullable=True)
    #: the execution that wrote the row (NULL: written unfenced, imported, adopted, or older)
    attempt: Mapped[int | None] = mapped_column(Integer, nullable=True)


class _ArchivedRow:
    """The columns every archived row carries: where it stood in the record, and who wrote and replaced it.

    ``mend_id`` names the one mend that moved it (unique across stores, so an import of
    another store's archive never collides with this store's own); ``attempt`` is the
    execution that wrote the row, ``superseded_by`` the one whose rows replaced it.
    """

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    mend_id: Mapped[str] = mapped_column(String(32))
    phase: Mapped[str] = mapped_column(String(16))
    episode: Mapped[int] = mapped_column(Integer)
    cell: Mapped[str] = mapped_column(String(64), default="")
    attempt: Mapped[int | None] = mapped_column(Integer, nullable=True)
    superseded_by: Mapped[int | None] = mapped_column(Integer, nullable=True)
    superseded_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class SupersededEpisode(_ArchivedRow, Base):
    """An episode row a diverged replay replaced: kept, never lost (``service.core.mending``)."""

    __tablename__ = "superseded_episodes"
    __table_args__ = (
        UniqueConstraint("job_id", "mend_id", "phase", "episode", "cell", name="uq_superseded_episodes_key"),
    )

    params: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime | None] = mapped_column(UTCDateTime, nullable=True)


class SupersededMetric(_ArchivedRow, Base):
    """A metric row a diverged replay replaced, with the attempt that wrote it (see ``_ArchivedRow``)."""

    __tablename__ = "superseded_metrics"
    __table_args__ = (
        UniqueConstraint("job_id", "mend_id", "phase", "episode", "cell", "name", name="uq_superseded_metrics_key"),
    )

    name: Mapped[str] = mapped_column(String(64))
    value: Mapped[float | None] = mapped_column(Float, nullable=True)


class Event(Base):
    """Append-only per-experiment log for live views (SSE resumes from ``seq``)."""

    __tablename__ = "events"
    __table_args__ = (UniqueConstraint("experiment_id", "seq", name="uq_events_seq"),)

    id: Mapped[int] = mapped_column(BigId, primary_key=True, autoincrement=True)
    experiment_id: Mapped[str] = mapped_column(ForeignKey("experiments.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)
    job_id: Mapped[str | None] = mapped_column(String(40), nullable=True)
    kind: Mapped[str] = mapped_column(String(32))
    payload: Mapped[dict[str, Any]] = mapped_column(JSONType, default=dict)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
