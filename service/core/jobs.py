"""The job state machine, as conditional UPDATEs.

    queued --claim--> running --finish--> finished
       ^                 |  \\--fail----> failed
       |                 |   \\-stop----> cancelled (cancel requested while running)
       +---requeue-------+ (SIGTERM, or lost: heartbeat too old)
    queued --cancel--> cancelled;  failed/cancelled --retry--> queued

``attempt`` is a fencing token: every re-enqueue increments it, and every write a worker
makes is conditioned on the row still carrying the worker's attempt.  A worker that was
declared lost but is in fact alive (a long GC pause, a network split, a horse orphaned
by its worker) finds its heartbeat refused and stops; its metric writes and its finish
are refused too (``fence``), so it can never add to or overwrite the state of the
execution that replaced it.  Several reapers may run at once: only the one whose UPDATE
matches wins.

``finished`` is checked, not assumed: a job finishes only when every episode its
schedule plans is stored (``Incomplete`` otherwise), and its summary and
``episodes_done`` are computed from the stored rows.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, or_, select, update
from sqlalchemy.orm import Session

from casrl.spec import RunSpec
from service.core.contract import planned_episode_count, resolved_config
from service.core.events import append_event, append_events
from service.core.fencing import fence
from service.core.models import Job
from service.core.queue import Delivery
from service.core.records import EpisodeKey, stored_episode_keys, stored_summary
from service.core.settings import Settings
from service.core.types import utcnow


class InvalidTransition(Exception):
    pass


class Incomplete(Exception):
    """The run returned, but the store lacks some of its planned episodes."""

    def __init__(self, missing: list[EpisodeKey], planned: int) -> None:
        super().__init__(f"{len(missing)} of {planned} planned episodes are not stored (first: {missing[:3]})")
        self.missing = missing
        self.planned = planned


def job_id_for(experiment_id: str, env: str, method: str, seed: int) -> str:
    """Deterministic and path-safe: the same (experiment, env, method, seed) is one job."""
    digest = hashlib.sha256(f"{experiment_id}/{env}/{method}/{seed}".encode()).hexdigest()
    return "job_" + digest[:24]


def job_row(
    exp_id: str, run: RunSpec, queue: str, timeout: int, settings: Settings, now: datetime | None = None,
    run_key: str | None = None,
) -> dict[str, Any]:
    """A new job's row: its contract (``RunSpec.model_dump()`` and the resolved config), queued."""
    now = now or utcnow()
    return {
        "id": job_id_for(exp_id, run.env, run.method, run.seed),
        "experiment_id": exp_id,
        "key": f"{exp_id}/{run.env}/{run.method}/{run.seed}",
        "env": run.env,
        "method": run.method,
        "seed": run.seed,
        "run_spec": run.model_dump(mode="json"),
        "config": resolved_config(run),
        "run_key": run_key,
        "queue": queue,
        "timeout_s": int(timeout),
        "status": "queued",
        "attempt": 1,
        "max_attempts": settings.max_attempts,
        "lost_count": 0,
        "episodes_done": 0,
        "episodes_total": planned_episode_count(run),
        "cancel_requested": False,
        "enqueued_at": now,
        "created_at": now,
        "updated_at": now,
    }


def _delivery(job: Job, resume: bool = False) -> Delivery:
    """``resume``: the service's own recovery of started work, which goes to the front of its queue."""
    return Delivery(job_id=job.id, attempt=job.attempt, queue=job.queue, timeout_s=job.timeout_s, at_front=resume)



def _status_event(session: Session, job: Job | Any, status: str, **extra: Any) -> None:
    append_event(
        session,
        job.experiment_id,
        "job.status",
        {"status": status, "attempt": extra.pop("attempt", job.attempt), **extra},
        job_id=job.id,
    )


def _update_returning(session: Session, stmt: Any) -> Job | None:
    row = session.execute(stmt.returning(Job.id)).first()
    if row is None:
        return None
    session.expire_all()
    return session.get(Job, row[0])


def claim(
    session: Session,
    job_id: str,
    attempt: int,
    worker: str,
    worker_pid: int | None = None,
    artifact_url: str | None = None,
    episodes_total: int | None = None,
) -> Job | None:
    """queued -> running for this execution, or None if the execution is stale or cancelled."""
    now = utcnow()
    values: dict[str, Any] = {"worker_pid": worker_pid}
    if artifact_url is not None:
        values["artifact_url"] = artifact_url
    if episodes_total is not None:
        values["episodes_total"] = episodes_total
    job = _update_returning(
        session,
        update(Job)
        .where(Job.id == job_id, Job.attempt == attempt, Job.status == "queued", Job.cancel_requested.is_(False))
        # the position is this execution's: a restart without a checkpoint must not show the last attempt's
        .values(status="running", worker=worker, heartbeat_at=now, started_at=now, updated_at=now,
                current_phase=None, current_episode=None, **values),
    )
    if job is not None:
        _status_event(session, job, "running", worker=worker)
    return job


@dataclass(frozen=True)
class Beat:
    alive: bool  # False: this execution has been replaced or ended elsewhere: stop now
    cancel: bool


def heartbeat(session: Session, job_id: str, attempt: int, progress: dict[str, Any] | None = None) -> Beat:
    values: dict[str, Any] = {"heartbeat_at": utcnow()}
    if progress:
        values.update({k: v for k, v in progress.items() if k in _PROGRESS_KEYS})
    row = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.attempt == attempt, Job.status == "running")
        .values(**values)
        .returning(Job.cancel_requested)
    ).first()
    if row is None:
        return Beat(alive=False, cancel=False)
    return Beat(alive=True, cancel=bool(row[0]))


def peek(session: Session, job_id: str, attempt: int) -> Beat:
    """The cheap read between heartbeats: is this execution still current, is cancel asked?"""
    row = session.execute(select(Job.attempt, Job.status, Job.cancel_requested).where(Job.id == job_id)).first()
    if row is None or row[0] != attempt or row[1] != "running":
        return Beat(alive=False, cancel=False)
    return Beat(alive=True, cancel=bool(row[2]))


#: ``episodes_done`` is not among them: it is counted from the stored rows (records.py)
_PROGRESS_KEYS = {"episodes_total", "current_phase", "current_episode"}


def _end(session: Session, job_id: str, attempt: int, status: str, **values: Any) -> Job | None:
    now = utcnow()
    job = _update_returning(
        session,
        update(Job)
        .where(Job.id == job_id, Job.attempt == attempt, Job.status == "running")
        .values(status=status, finished_at=now, updated_at=now, **values),
    )
    if job is not None:
        extra = {"error": values["error"]} if values.get("error") else {}
        _status_event(session, job, status, **extra)
    return job


def finish(
    session: Session, job_id: str, attempt: int, summary: dict[str, Any], planned: list[EpisodeKey] | None = None
) -> Job | None:
    """running -> finished, only for the current attempt and only if the store is complete.

    ``planned``: every (phase, episode, cell) the run's schedule holds; if any is not
    stored, raises ``Incomplete`` and changes nothing.  The stored summary is computed
    from the metric rows (``summary`` contributes only keys that are not per-phase, such
    as ``resumed_from``), so it covers every stored episode, resumed or not.
    """
    fence(session, job_id, attempt)
    stored = stored_episode_keys(session, job_id)
    if planned is not None:
        missing = [k for k in planned if k not in stored]
        if missing:
            raise Incomplete(missing, len(planned))
    final = {k: v for k, v in summary.items() if not isinstance(v, dict)}
    final.update(stored_summary(session, job_id))
    if planned is not None:
        final["episodes"] = len(planned)
    final.update(mended_summary(session, job_id))
    return _end(session, job_id, attempt, "finished", summary=final, error=None, traceback=None,
                episodes_done=len(stored))


def mended_summary(session: Session, job_id: str) -> dict[str, Any]:
    """``record_mended`` and ``superseded_rows`` for a job whose record a diverged replay mended, else nothing.

    Left out for every other job, so their summaries keep the shape they always had; an
    export's ``jobs.json`` carries the summary, so it says so even to a reader that
    ignores the archive files.
    """
    n = int(session.scalar(select(Job.superseded_rows).where(Job.id == job_id)) or 0)
    return {"record_mended": True, "superseded_rows": n} if n else {}


def fail(session: Session, job_id: str, attempt: int, error: str, tb: str | None) -> Job | None:
    return _end(session, job_id, attempt, "failed", error=error[:4000], traceback=(tb or "")[-20_000:] or None)


def stop_cancelled(session: Session, job_id: str, attempt: int) -> Job | None:
    return _end(session, job_id, attempt, "cancelled", error=None)


def requeue(
    session: Session, job_id: str, attempt: int, *, reason: str, lost: bool
) -> Delivery | None:
    """running(attempt) -> queued(attempt + 1); the max_attempts-th loss fails the job instead.

    ``max_attempts`` bounds executions that were *lost* (worker or machine gone):
    preemption (SIGTERM) does not count, it is not the job's fault.
    Returns the delivery to enqueue, or None when another process got there first or the
    job has failed for good.
    """
    job = session.get(Job, job_id)
    if job is None or job.attempt != attempt or job.status != "running":
        return None
    now = utcnow()
    lost_count = job.lost_count + (1 if lost else 0)
    if lost and lost_count >= job.max_attempts:
        _end(
            session,
            job_id,
            attempt,
            "failed",
            lost_count=lost_count,
            error=f"lost {lost_count} time(s), last: {reason}; max_attempts={job.max_attempts} reached",
            traceback=None,
        )
        return None
    if job.cancel_requested:
        stop_cancelled(session, job_id, attempt)
        return None
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.attempt == attempt, Job.status == "running")
        .values(
            status="queued",
            attempt=attempt + 1,
            lost_count=lost_count,
            worker=None,
            worker_pid=None,
            heartbeat_at=None,
            enqueued_at=now,
            updated_at=now,
        )
    )
    if result.rowcount != 1:
        return None
    session.expire_all()
    job = session.get(Job, job_id)
    assert job is not None
    _status_event(session, job, "queued", reason=reason, lost=lost)
    return _delivery(job, resume=True)


def running_on(session: Session, worker: str) -> list[tuple[str, int]]:
    """The running executions a worker (by name) holds, e.g. one that just died."""
    rows = session.execute(select(Job.id, Job.attempt).where(Job.status == "running", Job.worker == worker)).all()
    return [(r[0], r[1]) for r in rows]


def stale_running(session: Session, timeout_s: float, limit: int = 500) -> list[tuple[str, int]]:
    cutoff = utcnow() - timedelta(seconds=timeout_s)
    rows = session.execute(
        select(Job.id, Job.attempt)
        .where(
            Job.status == "running",
            or_(Job.heartbeat_at < cutoff, and_(Job.heartbeat_at.is_(None), Job.started_at < cutoff)),
        )
        .limit(limit)
    ).all()
    return [(r[0], r[1]) for r in rows]


def old_queued(session: Session, older_than_s: float, limit: int = 2000) -> list[tuple[str, int]]:
    cutoff = utcnow() - timedelta(seconds=older_than_s)
    rows = session.execute(
        select(Job.id, Job.attempt)
        .where(Job.status == "queued", Job.enqueued_at < cutoff)
        .order_by(Job.enqueued_at)
        .limit(limit)
    ).all()
    return [(r[0], r[1]) for r in rows]


def redeliver(session: Session, job_id: str, attempt: int) -> Delivery | None:
    """A queued job whose RQ entry vanished gets a fresh execution (attempt + 1)."""
    now = utcnow()
    job = _update_returning(
        session,
        update(Job)
        .where(Job.id == job_id, Job.attempt == attempt, Job.status == "queued")
        .values(attempt=attempt + 1, enqueued_at=now, updated_at=now),
    )
    if job is None:
        return None
    _status_event(session, job, "queued", reason="redelivered: queue entry missing")
    return _delivery(job, resume=True)


def cancel_job(session: Session, job_id: str) -> tuple[Job, list[tuple[str, int]]]:
    """Queued: cancelled now.  Running: flagged; the job stops at its next control poll.

    Returns the job and the queued executions whose RQ entries can be dropped.
    """
    job = session.get(Job, job_id)
    if job is None:
        raise KeyError(job_id)
    now = utcnow()
    if job.status == "queued":
        session.execute(
            update(Job)
            .where(Job.id == job_id, Job.status == "queued")
            .values(status="cancelled", cancel_requested=True, finished_at=now, updated_at=now)
        )
        _status_event(session, job, "cancelled")
        session.expire_all()
        return session.get(Job, job_id), [(job.id, job.attempt)]  # type: ignore[return-value]
    if job.status == "running" and not job.cancel_requested:
        session.execute(update(Job).where(Job.id == job_id).values(cancel_requested=True, updated_at=now))
        _status_event(session, job, "running", cancel_requested=True)
        session.expire_all()
        return session.get(Job, job_id), []  # type: ignore[return-value]
    return job, []


def cancel_experiment(session: Session, experiment_id: str, keep_running: bool = False) -> list[tuple[str, int]]:
    """Queued jobs -> cancelled; running ones are asked to stop, unless ``keep_running`` (a drain:
    they finish, nothing new starts, and resubmitting the spec resumes the cancelled ones)."""
    now = utcnow()
    queued = session.execute(
        update(Job)
        .where(Job.experiment_id == experiment_id, Job.status == "queued")
        .values(status="cancelled", cancel_requested=True, finished_at=now, updated_at=now)
        .returning(Job.id, Job.attempt)
    ).all()
    running = [] if keep_running else session.execute(
        update(Job)
        .where(Job.experiment_id == experiment_id, Job.status == "running", Job.cancel_requested.is_(False))
        .values(cancel_requested=True, updated_at=now)
        .returning(Job.id, Job.attempt)
    ).all()
    events = [(r[0], "job.status", {"status": "cancelled", "attempt": r[1]}) for r in queued]
    events += [(r[0], "job.status", {"status": "running", "attempt": r[1], "cancel_requested": True}) for r in running]
    append_events(session, experiment_id, events)
    return [(r[0], r[1]) for r in queued]


def retry_job(session: Session, job_id: str) -> Delivery:
    """failed/cancelled -> queued with a fresh attempt budget; resumes from the last checkpoint."""
    job = session.get(Job, job_id)
    if job is None:
        raise KeyError(job_id)
    if job.status not in ("failed", "cancelled"):
        raise InvalidTransition(f"job {job_id} is {job.status}; only failed or cancelled jobs can be retried")
    now = utcnow()
    result = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.attempt == job.attempt, Job.status.in_(("failed", "cancelled")))
        .values(
            status="queued",
            attempt=job.attempt + 1,
            lost_count=0,
            cancel_requested=False,
            error=None,
            traceback=None,
            worker=None,
            worker_pid=None,
            heartbeat_at=None,
            finished_at=None,
            enqueued_at=now,
            updated_at=now,
        )
    )
    if result.rowcount != 1:
        raise InvalidTransition(f"job {job_id} changed while retrying; try again")
    session.expire_all()
    job = session.get(Job, job_id)
    assert job is not None
    _status_event(session, job, "queued", reason="retry")
    return _delivery(job)
