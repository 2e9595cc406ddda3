"""Read-side queries: the only place that knows how to ask the store questions.

The API routes, the CLI and the aggregation layer (means across seeds, figures, SSE)
call these functions with a session; none of them builds SQL of its own.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from sqlalchemy import Float, case, cast, func, select
from sqlalchemy.orm import Session

from service.core.models import JOB_STATUSES, TERMINAL_STATUSES, Episode, Experiment, Job, Metric


# ----------------------------------------------------------------------------- experiments
def get_experiment(session: Session, experiment_id: str) -> Experiment | None:
    return session.get(Experiment, experiment_id)


def list_experiments(session: Session, limit: int = 50, offset: int = 0) -> tuple[list[Experiment], int]:
    total = session.scalar(select(func.count()).select_from(Experiment)) or 0
    items = session.scalars(
        select(Experiment).order_by(Experiment.created_at.desc(), Experiment.id).limit(limit).offset(offset)
    ).all()
    return list(items), int(total)


@dataclass
class Progress:
    """Status counts and completion of a set of jobs (an experiment, or one method in it)."""

    counts: dict[str, int] = field(default_factory=lambda: {s: 0 for s in JOB_STATUSES})
    total: int = 0
    fraction: float = 0.0
    episodes_done: int = 0
    #: the episodes the jobs' schedules plan (a job planned before this was stored counts 0)
    episodes_total: int = 0

    @property
    def status(self) -> str:
        c = self.counts
        if self.total == 0:
            return "empty"
        if c["running"]:
            return "running"
        if c["queued"]:
            return "running" if any(c[s] for s in TERMINAL_STATUSES) else "queued"
        if c["finished"] == self.total:
            return "finished"
        return "failed" if c["failed"] else "cancelled"


_FRACTION = func.sum(
    case(
        (Job.status.in_(TERMINAL_STATUSES), 1.0),
        (Job.episodes_total > 0, cast(Job.episodes_done, Float) / cast(Job.episodes_total, Float)),
        else_=0.0,
    )
)


def _progress_rows(session: Session, *where: Any, group: list[Any]) -> list[Any]:
    return session.execute(
        select(*group, Job.status, func.count(), _FRACTION, func.sum(Job.episodes_done), func.sum(Job.episodes_total))
        .where(*where)
        .group_by(*group, Job.status)
    ).all()


def experiment_progress(session: Session, experiment_id: str) -> Progress:
    return progress_by(session, [experiment_id]).get(experiment_id, Progress())


def progress_by(session: Session, experiment_ids: list[str]) -> dict[str, Progress]:
    """Progress of several experiments in one query (the list page)."""
    out: dict[str, Progress] = defaultdict(Progress)
    if not experiment_ids:
        return {}
    fractions: dict[str, float] = defaultdict(float)
    for exp_id, status, n, frac, done, planned in _progress_rows(
        session, Job.experiment_id.in_(experiment_ids), group=[Job.experiment_id]
    ):
        p = out[exp_id]
        p.counts[status] = int(n)
        p.total += int(n)
        p.episodes_done += int(done or 0)
        p.episodes_total += int(planned or 0)
        fractions[exp_id] += float(frac or 0.0)
    for exp_id, p in out.items():
        p.fraction = fractions[exp_id] / p.total if p.total else 0.0
    return dict(out)


def method_progress(session: Session, experiment_id: str) -> dict[tuple[str, str], Progress]:
    """Per (env, method) progress: the CLI draws one bar per method from this."""
    out: dict[tuple[str, str], Progress] = defaultdict(Progress)
    fractions: dict[tuple[str, str], float] = defaultdict(float)
    for env, method, status, n, frac, done, planned in _progress_rows(
        session, Job.experiment_id == experiment_id, group=[Job.env, Job.method]
    ):
        p = out[(env, method)]
        p.counts[status] = int(n)
        p.total += int(n)
        p.episodes_done += int(done or 0)
        p.episodes_total += int(planned or 0)
        fractions[(env, method)] += float(frac or 0.0)
    for key, p in out.items():
        p.fraction = fractions[key] / p.total if p.total else 0.0
    return dict(sorted(out.items()))


# ----------------------------------------------------------------------------- jobs
def get_job(session: Session, job_id: str) -> Job | None:
    return session.get(Job, job_id)


def list_jobs(
    session: Session,
    experiment_id: str,
    status: str | None = None,
    method: str | None = None,
    limit: int = 100,
    offset: int = 0,
) -> tuple[list[Job], int]:
    where = [Job.experiment_id == experiment_id]
    if status is not None:
        where.append(Job.status == status)
    if method is not None:
        where.append(Job.method == method)
    total = session.scalar(select(func.count()).select_from(Job).where(*where)) or 0
    items = session.scalars(
        select(Job).where(*where).order_by(Job.env, Job.method, Job.seed).limit(limit).offset(offset)
    ).all()
    return list(items), int(total)


# ----------------------------------------------------------------------------- metrics
def metrics_for_job(
    session: Session,
    job_id: str,
    phase: str | None = None,
    name: str | None = None,
    after_id: int = 0,
    limit: int = 1000,
) -> list[Metric]:
    """A page of a job's metric rows in insertion order; page on with the last row's id."""
    where = [Metric.job_id == job_id, Metric.id > after_id]
    if phase is not None:
        where.append(Metric.phase == phase)
    if name is not None:
        where.append(Metric.name == name)
    return list(session.scalars(select(Metric).where(*where).order_by(Metric.id).limit(limit)))


@dataclass(frozen=True)
class MetricRow:
    job_id: str
    env: str
    method: str
    seed: int
    phase: str
    episode: int
    cell: str | None
    name: str
    value: float | None


def metrics_for_experiment(
    session: Session,
    experiment_id: str,
    phase: str | None = None,
    name: str | None = None,
    method: str | None = None,
) -> list[MetricRow]:
    """Every metric row of an experiment with its job's (env, method, seed): for aggregation."""
    where = [Job.experiment_id == experiment_id]
    if phase is not None:
        where.append(Metric.phase == phase)
    if name is not None:
        where.append(Metric.name == name)
    if method is not None:
        where.append(Job.method == method)
    rows = session.execute(
        select(
            Metric.job_id, Job.env, Job.method, Job.seed, Metric.phase, Metric.episode, Metric.cell, Metric.name, Metric.value
        )
        .join(Job, Job.id == Metric.job_id)
        .where(*where)
        .order_by(Job.env, Job.method, Job.seed, Metric.phase, Metric.episode, Metric.cell, Metric.name)
    ).all()
    return [MetricRow(r[0], r[1], r[2], int(r[3]), r[4], int(r[5]), r[6] or None, r[7], r[8]) for r in rows]


def episodes_for_experiment(
    session: Session, experiment_id: str, phase: str | None = None
) -> list[tuple[str, str, int, str, int, str | None, dict[str, Any]]]:
    """(job_id, method, seed, phase, episode, cell, params) rows: the context of each episode."""
    where = [Job.experiment_id == experiment_id]
    if phase is not None:
        where.append(Episode.phase == phase)
    rows = session.execute(
        select(Episode.job_id, Job.method, Job.seed, Episode.phase, Episode.episode, Episode.cell, Episode.params)
        .join(Job, Job.id == Episode.job_id)
        .where(*where)
        .order_by(Job.method, Job.seed, Episode.phase, Episode.episode, Episode.cell)
    ).all()
    return [(r[0], r[1], int(r[2]), r[3], int(r[4]), r[5] or None, dict(r[6] or {})) for r in rows]


def metric_count(session: Session, job_id: str) -> int:
    return int(session.scalar(select(func.count()).select_from(Metric).where(Metric.job_id == job_id)) or 0)


# ----------------------------------------------------------------------------- results (aggregation, exports)
def event_seq(session: Session, experiment_id: str) -> int | None:
    """The experiment's last event number: everything up to it has committed."""
    value = session.scalar(select(Experiment.event_seq).where(Experiment.id == experiment_id))
    return None if value is None else int(value)


@dataclass(frozen=True)
class JobState:
    """What the results views need to know about a job, without its traceback."""

    id: str
    env: str
    method: str
    seed: int
    status: str
    attempt: int
    episodes_done: int
    episodes_total: int | None
    current_phase: str | None
    current_episode: int | None
    error: str | None
    run_spec: dict[str, Any]
    #: the resolved ``casrl.Config`` stored with the job (None for older rows)
    config: dict[str, Any] | None = None


def job_states(session: Session, experiment_id: str) -> list[JobState]:
    """Every job of an experiment in (env, method, seed) order, in one lean query."""
    rows = session.execute(
        select(
            Job.id, Job.env, Job.method, Job.seed, Job.status, Job.attempt, Job.episodes_done, Job.episodes_total,
            Job.current_phase, Job.current_episode, Job.error, Job.run_spec, Job.config,
        )
        .where(Job.experiment_id == experiment_id)
        .order_by(Job.env, Job.method, Job.seed)
    ).all()
    return [
        JobState(r[0], r[1], r[2], int(r[3]), r[4], int(r[5]), int(r[6] or 0), r[7], r[8], r[9], r[10], dict(r[11] or {}),
                 None if r[12] is None else dict(r[12]))
        for r in rows
    ]


def metric_values(
    session: Session, experiment_id: str, phase: str, name: str
) -> list[tuple[str, int, str, float | None]]:
    """``(job_id, episode, cell, value)`` of one metric in one phase, every job: one lean query."""
    return [
        (r[0], int(r[1]), r[2] or "", r[3])
        for r in session.execute(
            select(Metric.job_id, Metric.episode, Metric.cell, Metric.value)
            .join(Job, Job.id == Metric.job_id)
            .where(Job.experiment_id == experiment_id, Metric.phase == phase, Metric.name == name)
        )
    ]


def iter_job_metrics(session: Session, job_id: str, batch: int = 5000) -> Iterator[list[tuple[str, int, str, str, float | None]]]:
    """A job's ``(phase, episode, cell, name, value)`` rows in batches, never all at once.

    Ordered like the unique key ``(job_id, phase, episode, cell, name)``, so both
    databases walk that index instead of sorting; ``yield_per`` makes PostgreSQL use a
    server-side cursor.
    """
    stmt = (
        select(Metric.phase, Metric.episode, Metric.cell, Metric.name, Metric.value)
        .where(Metric.job_id == job_id)
        .order_by(Metric.phase, Metric.episode, Metric.cell, Metric.name)
        .execution_options(yield_per=batch)
    )
    for part in session.execute(stmt).partitions(batch):
        yield [(r[0], int(r[1]), r[2] or "", r[3], r[4]) for r in part]
