"""Response bodies of the HTTP API (what the OpenAPI document promises)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, Field

from service.core.models import Experiment, Job, Metric
from service.core.queries import Progress


class Counts(BaseModel):
    queued: int = 0
    running: int = 0
    finished: int = 0
    failed: int = 0
    cancelled: int = 0


class ProgressOut(BaseModel):
    status: str = Field(..., description="queued | running | finished | failed | cancelled | empty")
    counts: Counts
    total: int
    fraction: float = Field(..., ge=0, le=1, description="mean per-job completion (episodes done / total)")
    episodes_done: int

    @classmethod
    def of(cls, p: Progress) -> ProgressOut:
        return cls(
            status=p.status,
            counts=Counts(**p.counts),
            total=p.total,
            fraction=min(1.0, max(0.0, p.fraction)),
            episodes_done=p.episodes_done,
        )


class JobBrief(BaseModel):
    id: str
    key: str = Field(..., description="experiment/env/method/seed")
    env: str
    method: str
    seed: int
    status: str
    attempt: int


class JobOut(JobBrief):
    experiment_id: str
    queue: str
    max_attempts: int
    lost_count: int
    episodes_done: int
    episodes_total: int | None
    current_phase: str | None
    current_episode: int | None
    cancel_requested: bool
    worker: str | None
    heartbeat_at: datetime | None
    enqueued_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    created_at: datetime
    updated_at: datetime
    error: str | None
    traceback: str | None
    summary: dict[str, Any] | None
    run_spec: dict[str, Any]
    checkpoint_uri: str | None = None

    @classmethod
    def of(cls, job: Job, checkpoint_uri: str | None = None) -> JobOut:
        return cls(**_cols(job, cls), checkpoint_uri=checkpoint_uri)


def brief(job: Job) -> JobBrief:
    return JobBrief(**_cols(job, JobBrief))


def _cols(obj: Any, model: type[BaseModel]) -> dict[str, Any]:
    return {name: getattr(obj, name) for name in model.model_fields if hasattr(obj, name) and name != "checkpoint_uri"}


class MethodProgress(BaseModel):
    env: str
    method: str
    progress: ProgressOut


class ExperimentOut(BaseModel):
    id: str
    name: str
    created_at: datetime
    priority: str
    job_count: int
    spec: dict[str, Any]
    progress: ProgressOut
    methods: list[MethodProgress] | None = None
    jobs: list[JobBrief] | None = Field(None, description="present in the response to POST /experiments")
    created: bool | None = Field(None, description="False when an Idempotency-Key matched an earlier submission")
    warnings: list[str] = Field(default_factory=list)
    reuse: dict[str, int] | None = Field(
        None,
        description="on POST: jobs kept (finished), resumed (failed/cancelled, from their checkpoints), added, "
        "in_flight (queued/running) and adopted (results copied from a finished job with the same run key)",
    )

    @classmethod
    def of(cls, exp: Experiment, progress: Progress, **extra: Any) -> ExperimentOut:
        return cls(
            id=exp.id,
            name=exp.name,
            created_at=exp.created_at,
            priority=exp.priority,
            job_count=exp.job_count,
            spec=exp.spec,
            progress=ProgressOut.of(progress),
            **extra,
        )


class Page(BaseModel):
    total: int
    limit: int
    offset: int


class ExperimentPage(Page):
    items: list[ExperimentOut]


class JobPage(Page):
    items: list[JobOut]


class MetricOut(BaseModel):
    id: int
    phase: str
    episode: int
    cell: str | None
    name: str
    value: float | None = Field(..., description="null for a non-finite value")

    @classmethod
    def of(cls, m: Metric) -> MetricOut:
        return cls(id=m.id, phase=m.phase, episode=m.episode, cell=m.cell or None, name=m.name, value=m.value)


class MetricPage(BaseModel):
    job_id: str
    items: list[MetricOut]
    next_cursor: int | None = Field(None, description="pass as ?cursor= for the next page; null at the end")


class CancelOut(BaseModel):
    id: str
    cancelled: int = Field(..., description="queued jobs cancelled at once")
    stopping: int = Field(..., description="running jobs asked to stop")


class Check(BaseModel):
    ok: bool
    error: str | None = None


class HealthOut(BaseModel):
    status: str = Field(..., description="ok | degraded")
    redis: Check
    database: Check
    store: Check
    workers: int = Field(..., description="RQ workers registered in Redis")
    auth: bool = Field(..., description="whether writes require an API key")


class ErrorOut(BaseModel):
    detail: Any
