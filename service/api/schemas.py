"""Response bodies of the HTTP API (what the OpenAPI document promises)."""

from __future__ import annotations

from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from service.core.models import Experiment, Job, Metric
from service.core.queries import Progress
from service.core.queue import logical_queue, waiting_for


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
    episodes_total: int = Field(0, description="episodes the jobs' schedules plan, every phase")

    @classmethod
    def of(cls, p: Progress) -> ProgressOut:
        return cls(
            status=p.status,
            counts=Counts(**p.counts),
            total=p.total,
            fraction=min(1.0, max(0.0, p.fraction)),
            episodes_done=p.episodes_done,
            episodes_total=p.episodes_total,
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
    superseded_rows: int = Field(
        0, ge=0, description="metric rows a diverged replay moved out of the record into the archive (see record_mended)"
    )
    record_mended: bool = Field(
        False,
        description="a retry's replay computed other values than the stored rows (another kind of host), so the rows "
        "from that episode on were replaced by the retry's and archived; the job's events hold a job.record_diverged",
    )
    checkpoint_uri: str | None = None
    waiting_for: str | None = Field(
        None, description="for a queued job that no live worker serves: e.g. 'waiting for a cuda worker'"
    )

    @classmethod
    def of(cls, job: Job, checkpoint_uri: str | None = None, served: set[str] | None = None) -> JobOut:
        """``served``: the logical queues live workers serve (None: unknown, say nothing)."""
        waiting = None
        if served is not None and job.status == "queued" and logical_queue(job.queue) not in served:
            waiting = waiting_for(logical_queue(job.queue), str((job.run_spec or {}).get("device", "cpu")))
        mended = int(getattr(job, "superseded_rows", 0) or 0) > 0
        return cls(**_cols(job, cls), checkpoint_uri=checkpoint_uri, waiting_for=waiting, record_mended=mended)


def brief(job: Job) -> JobBrief:
    return JobBrief(**_cols(job, JobBrief))


def _cols(obj: Any, model: type[BaseModel]) -> dict[str, Any]:
    return {name: getattr(obj, name) for name in model.model_fields if hasattr(obj, name) and name not in _DERIVED}


_DERIVED = {"checkpoint_uri", "waiting_for", "record_mended"}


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


class PromoteOut(BaseModel):
    """The job is now at the head of ``queue`` (any other outcome is a 409 or a 503)."""

    id: str
    queue: str = Field(..., description="the physical queue the job waits in, e.g. cpu or cpu-high")


class MethodOut(BaseModel):
    name: str
    color: str = Field(..., description="the method's colour in every figure and in the dashboard (#rrggbb)")


class CatalogOut(BaseModel):
    methods: list[MethodOut] = Field(..., description="every method a spec may name, in the figures' order")
    envs: list[str] = Field(..., description="every environment a spec may name")
    phases: list[str] = Field(..., description="the phases a metric row may belong to")
    order: list[str] = Field(..., description="the methods with a fixed place in the palette")
    palette: list[str] = Field(..., description="the colours; a method outside `order` takes "
                               "palette[(len(order) + sum of its name's code points) % len(palette)], as the figures do")


class Check(BaseModel):
    ok: bool
    error: str | None = None


class HealthOut(BaseModel):
    status: str = Field(..., description="ok | degraded")
    redis: Check
    database: Check
    store: Check
    workers: int = Field(..., description="live workers of this store: presence keys their heartbeats refresh")
    auth: bool = Field(..., description="whether writes require an API key")
    store_id: str | None = Field(None, description="the database's identity (table store_identity)")
    queue_namespace: str | None = Field(None, description="the prefix of this store's queue names and Redis keys")
    artifact_root: str | None = Field(None, description="where this deployment keeps checkpoints")
    database_url: str | None = Field(None, description="the database URL, without its password")


class ErrorOut(BaseModel):
    detail: Any


# ----------------------------------------------------------------------------- results
# What the results endpoints answer (``service.results``).  Open models (extra fields
# pass through), so a new field in an answer is served before it is documented here.
class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


Num = float | None
StatusCounts = dict[str, int]


class SpreadOut(_Open):
    """A statistic across seeds: n, mean, sample std and the Student-t 95% band of the mean."""

    n: int
    mean: Num
    std: Num
    ci_low: Num
    ci_high: Num


class JobContribution(_Open):
    id: str
    seed: int
    status: str
    episodes: int = Field(..., description="episodes this job has written for the metric")
    last_episode: int | None
    error: str | None


class CurveOut(_Open):
    env: str
    method: str
    label: str
    episodes: list[int]
    n: list[int] = Field(..., description="seeds with a value, per episode")
    mean: list[Num]
    std: list[Num]
    ci_low: list[Num]
    ci_high: list[Num]
    seeds: int
    seeds_used: int
    seeds_with_data: int
    complete_through: int
    planned_episodes: int | None = Field(None, description="this method's own adaptive budget (adapt phase only)")
    status: StatusCounts
    jobs: list[JobContribution]


class CurvesOut(_Open):
    experiment_id: str
    metric: str
    phase: str
    include: str
    episodes: list[int]
    planned_episodes: int | None
    ci: str
    seq: int | None
    methods: list[CurveOut]
    notes: list[str]


class AxisOut(_Open):
    name: str
    values: list[float]
    unit: str | None
    nominal: float


class HeatmapMethodOut(_Open):
    env: str
    method: str
    mean: list[list[Num]] = Field(..., description="rows are y values, columns x values")
    std: list[list[Num]]
    n: list[list[int]]
    episodes: list[list[int]]
    seeds: int
    seeds_with_data: int
    status: StatusCounts


class HeatmapOut(_Open):
    experiment_id: str
    metric: str
    phase: str
    env: str | None
    include: str
    x: AxisOut | None
    y: AxisOut | None
    params: list[AxisOut]
    fixed: dict[str, float] = Field(..., description="the parameters held fixed, at these grid values")
    scale: dict[str, Num]
    cell: str
    seq: int | None
    methods: list[HeatmapMethodOut]


class ModelErrorMethodOut(_Open):
    env: str
    method: str
    status: StatusCounts
    phases: dict[str, dict[str, dict[str, Any]]] = Field(
        ..., description="phase -> mse_safe / mse_unsafe -> spread across seeds and the number of episodes"
    )


class CostMethodOut(BaseModel):
    env: str
    method: str
    status: dict[str, int]
    jobs_timed: int
    core_hours: float
    core_hours_by_phase: dict[str, float]
    core_hours_per_job: float | None
    core_hours_per_finished_job: float | None
    jobs_unfinished: int
    core_hours_remaining: float | None
    job_hours_remaining: float | None = Field(None, description="the unfinished jobs' wall hours left, summed (core-hours over threads)")
    longest_job_remaining_h: float | None = Field(None, description="the longest unfinished job's wall hours left")


class CostOut(BaseModel):
    """``GET /experiments/{id}/cost``: core-hours per method, from the episodes' measured wall times."""

    experiment_id: str
    definition: str
    remaining_definition: str
    seq: int
    core_hours: float
    core_hours_remaining: float
    job_hours_remaining: float
    jobs_unfinished: int
    jobs_unestimated: int
    longest_job_remaining_h: float
    methods: list[CostMethodOut]


class ModelErrorOut(_Open):
    experiment_id: str
    definition: str
    ci: str
    seq: int | None
    methods: list[ModelErrorMethodOut]


class SummaryMethodOut(_Open):
    env: str
    method: str
    seeds: int
    status: StatusCounts
    planned_adapt_episodes: int
    early_window: list[int]
    final_window: list[int]
    final_return: SpreadOut
    violation_rate: SpreadOut
    early_violation_rate: SpreadOut
    eval_return: SpreadOut
    eval_violation_rate: SpreadOut
    normalized_return: SpreadOut | None = Field(
        None, description="per seed, the mean of return / oracle_return over its feasible evaluation episodes "
        "(only where the experiment holds oracle jobs)"
    )
    normalized_final_return: SpreadOut | None = Field(None, description="the same over the final adaptive window")
    feasible_eval_return: SpreadOut | None = Field(None, description="the raw return on the feasible evaluation episodes")
    ceiling: dict[str, dict[str, int]] | None = Field(
        None, description="per phase: episodes with a feasible ceiling, with an infeasible one (left out), and unpaired"
    )


class ComparisonOut(_Open):
    """``a`` vs ``b`` on one per-seed statistic: the difference, its 95% Welch interval and Welch's t-test, and the paired test by seed."""

    env: str
    metric: str
    a: str
    b: str
    n_a: int
    n_b: int
    mean_a: Num
    mean_b: Num
    difference: Num
    ci_low: Num
    ci_high: Num
    t: Num
    df: Num
    p: Num
    note: str | None = None
    paired: dict[str, Any] | None = Field(
        None, description="the paired t-test by seed (n, mean_a, mean_b, difference, ci_low, ci_high, t, df, p); "
        "null where the two methods ran different episode schedules"
    )


class SummaryOut(_Open):
    experiment_id: str
    window: float
    definitions: dict[str, str]
    feasible_min: float | None = Field(None, description="the least oracle return of a feasible episode (null: no oracle jobs)")
    seq: int | None
    methods: list[SummaryMethodOut]
    comparisons: list[ComparisonOut]


class ClaimsOut(_Open):
    experiment_id: str
    window: float
    include: str
    alpha: float
    test: str
    seq: int | None
    claims: list[dict[str, Any]] = Field(..., description="per environment and claim: its checks, their tests and verdicts")
