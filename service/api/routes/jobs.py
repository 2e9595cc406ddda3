"""One job: its state, its metrics, and control (cancel, retry, promote)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, HTTPException, Path, Query
from redis.exceptions import RedisError

from casrl.run import PHASES
from service.api.auth import require_write
from service.api.context import ServiceContext
from service.api.deps import JOB_ID, ctx, served_queues
from service.api.routes.experiments import _drop
from service.api.schemas import CancelOut, ErrorOut, JobOut, MetricOut, MetricPage, PromoteOut
from service.core import jobs as transitions
from service.core import queries

router = APIRouter(prefix="/jobs", tags=["jobs"])

JobId = Annotated[str, Path(pattern=JOB_ID, description="a job id")]


def _checkpoint_uri(c: ServiceContext, job_id: str) -> str | None:
    try:
        return c.artifacts.uri("jobs", job_id, "checkpoints")
    except Exception:  # noqa: BLE001 - the URI is a convenience, never a reason to fail a read
        return None


@router.get("/{job_id}", response_model=JobOut, responses={404: {"model": ErrorOut}})
def get_job(job_id: JobId, c: ServiceContext = Depends(ctx)) -> JobOut:
    """Status, attempt, progress (current phase and episode), last heartbeat, error and traceback."""
    with c.db.read() as session:
        job = queries.get_job(session, job_id)
        if job is None:
            raise HTTPException(404, f"no job {job_id}")
    return JobOut.of(job, checkpoint_uri=_checkpoint_uri(c, job_id), served=served_queues(c))


@router.get("/{job_id}/metrics", response_model=MetricPage, responses={404: {"model": ErrorOut}})
def get_metrics(
    job_id: JobId,
    c: ServiceContext = Depends(ctx),
    phase: Annotated[str | None, Query(pattern="^(" + "|".join(PHASES) + ")$")] = None,
    name: Annotated[str | None, Query(max_length=64)] = None,
    cursor: Annotated[int, Query(ge=0, le=2**62, description="next_cursor of the previous page")] = 0,
    limit: Annotated[int, Query(ge=1, le=5000)] = 1000,
) -> MetricPage:
    """Metric rows in insertion order; stable under concurrent writes (keyset pagination)."""
    with c.db.read() as session:
        if queries.get_job(session, job_id) is None:
            raise HTTPException(404, f"no job {job_id}")
        rows = queries.metrics_for_job(session, job_id, phase, name, cursor, limit + 1)
    more = len(rows) > limit
    rows = rows[:limit]
    return MetricPage(
        job_id=job_id,
        items=[MetricOut.of(m) for m in rows],
        next_cursor=rows[-1].id if more and rows else None,
    )


@router.post(
    "/{job_id}/cancel",
    response_model=CancelOut,
    dependencies=[Depends(require_write)],
    responses={401: {"model": ErrorOut}, 404: {"model": ErrorOut}},
)
def cancel_job(job_id: JobId, c: ServiceContext = Depends(ctx)) -> CancelOut:
    """A queued job is cancelled at once; a running one stops at its next control poll."""
    with c.db.write() as session:
        try:
            job, dropped = transitions.cancel_job(session, job_id)
        except KeyError as exc:
            raise HTTPException(404, f"no job {job_id}") from exc
        stopping = int(job.status == "running" and job.cancel_requested)
    _drop(c, dropped)
    return CancelOut(id=job_id, cancelled=len(dropped), stopping=stopping)


@router.post(
    "/{job_id}/retry",
    response_model=JobOut,
    dependencies=[Depends(require_write)],
    responses={401: {"model": ErrorOut}, 404: {"model": ErrorOut}, 409: {"model": ErrorOut}},
)
def retry_job(job_id: JobId, c: ServiceContext = Depends(ctx)) -> JobOut:
    """Re-run a failed or cancelled job from its last checkpoint."""
    with c.db.write() as session:
        try:
            delivery = transitions.retry_job(session, job_id)
        except KeyError as exc:
            raise HTTPException(404, f"no job {job_id}") from exc
        except transitions.InvalidTransition as exc:
            raise HTTPException(409, str(exc)) from exc
    try:
        c.queue.enqueue([delivery])
    except RedisError:
        pass  # stored as queued: the reaper delivers it when Redis answers
    with c.db.read() as session:
        job = queries.get_job(session, job_id)
    assert job is not None
    return JobOut.of(job, checkpoint_uri=_checkpoint_uri(c, job_id))


@router.post(
    "/{job_id}/promote",
    response_model=PromoteOut,
    dependencies=[Depends(require_write)],
    responses={401: {"model": ErrorOut}, 404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 503: {"model": ErrorOut}},
)
def promote_job(job_id: JobId, c: ServiceContext = Depends(ctx)) -> PromoteOut:
    """Move a queued job to the head of its queue: the next free worker of that queue runs it.

    For running a study in the order that fits the time at hand (the cheap baselines of a
    seed before the next expensive job, say); priorities between experiments still hold,
    since a job only moves within its own queue.
    """
    with c.db.read() as session:
        job = queries.get_job(session, job_id)
        if job is None:
            raise HTTPException(404, f"no job {job_id}")
        if job.status != "queued":
            raise HTTPException(409, f"job {job_id} is {job.status}: only a queued job can be promoted")
        attempt, queue = job.attempt, job.queue
    try:
        promoted = c.queue.promote(job_id, attempt, queue)
    except RedisError as exc:
        raise HTTPException(503, f"Redis is unavailable: {exc}") from exc
    if not promoted:
        raise HTTPException(409, f"job {job_id} is not waiting in queue {queue}: a worker is taking it, or the reaper will re-enqueue it")
    return PromoteOut(id=job_id, queue=queue)
