"""Submitting, listing, inspecting and cancelling experiments."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Depends, Header, HTTPException, Path, Query, Response, status
from redis.exceptions import RedisError
from sqlalchemy.exc import IntegrityError

from service.api.auth import require_write
from service.api.context import ServiceContext
from service.api.deps import EXPERIMENT_ID, ctx, served_queues
from service.experiments import resubmit
from service.api.schemas import (
    CancelOut,
    ErrorOut,
    ExperimentOut,
    ExperimentPage,
    JobBrief,
    JobOut,
    JobPage,
    MethodProgress,
    ProgressOut,
    brief,
)
from service.core import jobs as transitions
from service.core import queries
from service.core.models import JOB_STATUSES
from service.experiments.spec import ExperimentSpec, SpecError, placement_warning
from service.experiments.submit import IdempotencyConflict

log = logging.getLogger(__name__)
router = APIRouter(prefix="/experiments", tags=["experiments"])

ExpId = Annotated[str, Path(pattern=EXPERIMENT_ID, description="an experiment id")]


class SpecRejected(Exception):
    def __init__(self, error: SpecError) -> None:
        self.error = error


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    response_model=ExperimentOut,
    dependencies=[Depends(require_write)],
    responses={
        200: {
            "model": ExperimentOut,
            "description": "an earlier submission with the same Idempotency-Key, or the same spec again (only what is missing runs)",
        },
        401: {"model": ErrorOut},
        409: {"model": ErrorOut, "description": "Idempotency-Key reused with a different spec"},
    },
)
def submit(
    spec: ExperimentSpec,
    response: Response,
    c: ServiceContext = Depends(ctx),
    idempotency_key: Annotated[
        str | None,
        Header(min_length=1, max_length=200, description="resubmitting with the same key returns the same experiment"),
    ] = None,
) -> ExperimentOut:
    """Expand a spec into (env x method x seed) jobs, store them and enqueue what must run.

    A spec submitted again runs only what is missing (``service.experiments.resubmit``): finished
    jobs with the same run key are kept or copied, failed and cancelled ones resume from
    their checkpoints; ``reuse`` in the answer counts each.
    """
    try:
        spec.check_configs()
    except SpecError as exc:
        raise SpecRejected(exc) from exc
    try:
        with c.db.write() as session:
            created = resubmit.submit(session, spec, c.settings, idempotency_key)
    except IdempotencyConflict as exc:
        raise HTTPException(409, "this Idempotency-Key was used with a different spec") from exc
    except IntegrityError:  # a concurrent request with the same key (or the same spec) won the insert
        with c.db.write() as session:
            created = resubmit.submit(session, spec, c.settings, idempotency_key)
    warnings: list[str] = []
    if created.deliveries:
        try:
            c.queue.enqueue(created.deliveries)
        except RedisError as exc:
            log.warning("enqueue failed: %s; the reaper delivers the stored jobs when Redis answers", exc)
            warnings.append("queue unavailable: jobs are stored and will be delivered when Redis answers")
        try:  # accepted either way: a worker for that queue may start later
            if (unserved := placement_warning(spec, c.queue.served_queues())) is not None:
                warnings.append(unserved)
        except RedisError:
            pass
    if not created.created:
        response.status_code = status.HTTP_200_OK
    with c.db.read() as session:
        exp = created.experiment
        jobs, _ = queries.list_jobs(session, exp.id, limit=exp.job_count)
        progress = queries.experiment_progress(session, exp.id)
    return ExperimentOut.of(
        exp, progress, jobs=[brief(j) for j in jobs], created=created.created, warnings=warnings, reuse=created.reuse or None
    )


@router.get("", response_model=ExperimentPage)
def list_experiments(
    c: ServiceContext = Depends(ctx),
    limit: Annotated[int, Query(ge=1, le=500)] = 50,
    offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
) -> ExperimentPage:
    """Newest first."""
    with c.db.read() as session:
        items, total = queries.list_experiments(session, limit, offset)
        progress = queries.progress_by(session, [e.id for e in items])
    return ExperimentPage(
        total=total,
        limit=limit,
        offset=offset,
        items=[ExperimentOut.of(e, progress.get(e.id, queries.Progress())) for e in items],
    )


@router.get("/{experiment_id}", response_model=ExperimentOut, responses={404: {"model": ErrorOut}})
def get_experiment(experiment_id: ExpId, c: ServiceContext = Depends(ctx)) -> ExperimentOut:
    """Status counts, overall progress, and progress per (env, method)."""
    with c.db.read() as session:
        exp = queries.get_experiment(session, experiment_id)
        if exp is None:
            raise HTTPException(404, f"no experiment {experiment_id}")
        progress = queries.experiment_progress(session, experiment_id)
        methods = [
            MethodProgress(env=env, method=method, progress=ProgressOut.of(p))
            for (env, method), p in queries.method_progress(session, experiment_id).items()
        ]
    return ExperimentOut.of(exp, progress, methods=methods)


@router.get("/{experiment_id}/jobs", response_model=JobPage, responses={404: {"model": ErrorOut}})
def list_jobs(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    status_: Annotated[str | None, Query(alias="status", pattern="^(" + "|".join(JOB_STATUSES) + ")$")] = None,
    method: Annotated[str | None, Query(max_length=64)] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=10_000_000)] = 0,
) -> JobPage:
    with c.db.read() as session:
        if queries.get_experiment(session, experiment_id) is None:
            raise HTTPException(404, f"no experiment {experiment_id}")
        items, total = queries.list_jobs(session, experiment_id, status_, method, limit, offset)
    served = served_queues(c) if any(j.status == "queued" for j in items) else None
    return JobPage(total=total, limit=limit, offset=offset, items=[JobOut.of(j, served=served) for j in items])


@router.post(
    "/{experiment_id}/cancel",
    response_model=CancelOut,
    dependencies=[Depends(require_write)],
    responses={401: {"model": ErrorOut}, 404: {"model": ErrorOut}},
)
def cancel_experiment(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    keep_running: Annotated[
        bool,
        Query(description="cancel only the queued jobs and let the running ones finish (a drain before a stop); "
                          "submitting the spec again resumes the cancelled ones"),
    ] = False,
) -> CancelOut:
    """Queued jobs are cancelled at once; running ones stop within about a second, keeping their metrics."""
    with c.db.write() as session:
        if queries.get_experiment(session, experiment_id) is None:
            raise HTTPException(404, f"no experiment {experiment_id}")
        before = queries.experiment_progress(session, experiment_id)
        dropped = transitions.cancel_experiment(session, experiment_id, keep_running=keep_running)
    _drop(c, dropped)
    return CancelOut(id=experiment_id, cancelled=len(dropped), stopping=0 if keep_running else before.counts["running"])


def _drop(c: ServiceContext, executions: list[tuple[str, int]]) -> None:
    try:
        c.queue.drop(executions)
    except RedisError:  # harmless: a worker skips a cancelled job when it dequeues it
        log.warning("could not drop cancelled jobs from Redis", exc_info=True)


__all__ = ["JobBrief", "SpecRejected", "router"]
