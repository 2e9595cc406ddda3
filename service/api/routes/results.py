"""Results of an experiment: aggregated curves, heatmaps, model error, summary, figures, exports.

All reads, all open.  The numbers come from :mod:`service.results` over the process's
:class:`~service.results.cache.MetricCache` (owned by the ``ServiceContext``), so they
follow running jobs.  Every JSON answer has a response model (``service.api.schemas``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import APIRouter, Depends, HTTPException, Path, Query, Request, Response
from fastapi.responses import FileResponse, StreamingResponse
from starlette.background import BackgroundTask

from casrl.run import PHASES
from service.api.auth import require_write
from service.api.context import ServiceContext
from service.api.deps import EXPERIMENT_ID, ctx
from service.api.schemas import ClaimsOut, CostOut, CurvesOut, ErrorOut, HeatmapOut, ModelErrorOut, SummaryOut
from service.core import queries
from service.results import claims, exports, figures, summary_table, transfer
from service.results.cache import MetricCache
from service.results.cost import cost
from service.results.curves import curves
from service.results.heatmap import heatmap, parse_at
from service.results.jobs import DEFAULT_WINDOW, NotFound, ResultError
from service.results.model_error import model_error
from service.results.summary import summary

router = APIRouter(prefix="/experiments", tags=["results"])
T = TypeVar("T")

ExpId = Annotated[str, Path(pattern=EXPERIMENT_ID, description="an experiment id")]
_NAME = r"^[A-Za-z0-9_.:-]{1,64}$"
MetricQ = Annotated[str, Query(pattern=_NAME, description="metric name, e.g. return, violation_rate, mse_safe")]
PhaseQ = Annotated[str, Query(pattern="^(" + "|".join(PHASES) + ")$")]
EnvQ = Annotated[str | None, Query(pattern=_NAME, description="only this environment")]
WindowQ = Annotated[float, Query(gt=0, le=1, description="early / final window as a fraction of the adaptive episodes")]
MethodQ = Annotated[str | None, Query(pattern=_NAME, description="only this method")]
IncludeQ = Annotated[
    str,
    Query(pattern="^(all|finished)$", description="all: running, failed and cancelled jobs contribute what they wrote"),
]
FigFmt = Annotated[str, Path(pattern="^(png|svg)$")]
FeasibleQ = Annotated[
    float | None,
    Query(ge=0, le=1e9, description="ceiling metrics: the least oracle return of a feasible episode (default: the "
          "service's CASRL_FEASIBLE_MIN, 100)"),
]
ERRORS: dict[int | str, dict[str, Any]] = {404: {"model": ErrorOut}, 422: {"model": ErrorOut}}


def metric_cache(c: ServiceContext = Depends(ctx)) -> MetricCache:
    """The process's metric cache, owned by its ``ServiceContext``."""
    return c.metric_cache


def _run(c: ServiceContext, fn: Callable[..., T], cache: MetricCache, experiment_id: str, **kw: Any) -> T:
    if "feasible_min" in kw and kw["feasible_min"] is None:
        kw["feasible_min"] = c.settings.feasible_min
    try:
        with c.db.read() as session:
            return fn(session, cache, experiment_id, **kw)
    except NotFound as exc:
        raise HTTPException(404, f"no experiment {experiment_id}") from exc
    except ResultError as exc:
        raise HTTPException(422, str(exc)) from exc


def _figure(data: bytes, fmt: str, name: str) -> Response:
    return Response(
        data,
        media_type=figures.FORMATS[fmt],
        headers={"Content-Disposition": f'inline; filename="{name}.{fmt}"', "Cache-Control": "no-store"},
    )


# ----------------------------------------------------------------------------- curves
@router.get("/{experiment_id}/curves", response_model=CurvesOut, responses=ERRORS)
def get_curves(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    metric: MetricQ = "return",
    phase: PhaseQ = "adapt",
    env: EnvQ = None,
    method: MethodQ = None,
    include: IncludeQ = "all",
    feasible_min: FeasibleQ = None,
) -> dict[str, Any]:
    """Per method on a common episode axis: n (seeds with a value), mean, std and a 95% Student-t band.

    Seeds that have not reached an episode (running jobs) or never will (failed,
    cancelled) are left out of that episode's statistics; ``n``, ``jobs`` and ``notes``
    report who contributed what.
    """
    return _run(c, curves, cache, experiment_id, metric=metric, phase=phase, env=env, method=method, include=include,
                feasible_min=feasible_min)


@router.get("/{experiment_id}/curves.{fmt}", responses=ERRORS, response_class=Response)
def get_curves_figure(
    experiment_id: ExpId,
    fmt: FigFmt,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    metric: Annotated[str, Query(pattern=r"^[A-Za-z0-9_.:,-]{1,300}$", description="one or more, comma-separated")] = "return,violation_rate",
    phase: PhaseQ = "adapt",
    env: EnvQ = None,
    include: IncludeQ = "all",
    feasible_min: FeasibleQ = None,
) -> Response:
    """Curves with 95% bands, one panel per metric and one line per method (PNG or SVG)."""
    names = [m for m in metric.split(",") if m][:6]
    panels = [_run(c, curves, cache, experiment_id, metric=m, phase=phase, env=env, include=include,
                   feasible_min=feasible_min) for m in names]
    return _figure(figures.curves_figure(panels, fmt), fmt, f"{experiment_id}-curves")


# ----------------------------------------------------------------------------- heatmap
def _heatmap(c: ServiceContext, cache: MetricCache, experiment_id: str, **kw: Any) -> dict[str, Any]:
    try:
        kw["at"] = parse_at(kw.get("at"))
    except ResultError as exc:
        raise HTTPException(422, str(exc)) from exc
    return _run(c, heatmap, cache, experiment_id, **kw)


AxisQ = Annotated[str | None, Query(pattern=_NAME, description="a disturbance parameter (default: the first two varied)")]
AtQ = Annotated[
    str | None,
    Query(max_length=500, description="values of the other parameters, e.g. 'c_m=0.6,a_psi=0'; default: nearest to nominal"),
]


@router.get("/{experiment_id}/heatmap", response_model=HeatmapOut, responses=ERRORS)
def get_heatmap(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    metric: MetricQ = "return",
    method: MethodQ = None,
    env: EnvQ = None,
    x: AxisQ = None,
    y: AxisQ = None,
    at: AtQ = None,
    include: IncludeQ = "all",
    feasible_min: FeasibleQ = None,
) -> dict[str, Any]:
    """The evaluation grid on axes (x, y), other parameters held at ``at``: per method and cell, mean over seeds and counts."""
    return _heatmap(c, cache, experiment_id, metric=metric, method=method, env=env, x=x, y=y, at=at, include=include,
                    feasible_min=feasible_min)


@router.get("/{experiment_id}/heatmap.{fmt}", responses=ERRORS, response_class=Response)
def get_heatmap_figure(
    experiment_id: ExpId,
    fmt: FigFmt,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    metric: MetricQ = "return",
    method: MethodQ = None,
    env: EnvQ = None,
    x: AxisQ = None,
    y: AxisQ = None,
    at: AtQ = None,
    include: IncludeQ = "all",
    feasible_min: FeasibleQ = None,
) -> Response:
    """Heatmaps side by side per method on one shared colour scale (PNG or SVG)."""
    payload = _heatmap(c, cache, experiment_id, metric=metric, method=method, env=env, x=x, y=y, at=at, include=include,
                       feasible_min=feasible_min)
    return _figure(figures.heatmap_figure(payload, fmt), fmt, f"{experiment_id}-heatmap")


# ----------------------------------------------------------------------------- cost, model error, summary
def _per_env_route(path: str, fn: Callable[..., dict[str, Any]], model: type, name: str, doc: str) -> None:
    """A results endpoint whose only options are ``env`` and ``include`` (cost, model error)."""

    def endpoint(
        experiment_id: ExpId,
        c: ServiceContext = Depends(ctx),
        cache: MetricCache = Depends(metric_cache),
        env: EnvQ = None,
        include: IncludeQ = "all",
    ) -> dict[str, Any]:
        return _run(c, fn, cache, experiment_id, env=env, include=include)

    endpoint.__name__, endpoint.__doc__ = name, doc  # the OpenAPI operation and its description
    router.get(f"/{{experiment_id}}/{path}", response_model=model, responses=ERRORS)(endpoint)


_per_env_route("cost", cost, CostOut, "get_cost",
               "Core-hours per method (in all, per phase, per job), from every episode's measured wall time, "
               "and an estimate of what is left (core-hours and wall hours, from the finished jobs' cost per episode and phase).")
_per_env_route("model-error", model_error, ModelErrorOut, "get_model_error",
               "One-step MSE in the safe (``mse_safe``) and unsafe (``mse_unsafe``) region, per method and phase.")


@router.get("/{experiment_id}/model-error.{fmt}", responses=ERRORS, response_class=Response)
def get_model_error_figure(
    experiment_id: ExpId,
    fmt: FigFmt,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    env: EnvQ = None,
    include: IncludeQ = "all",
) -> Response:
    """Bars of safe / unsafe model error per method and phase, with 95% intervals (PNG or SVG)."""
    payload = _run(c, model_error, cache, experiment_id, env=env, include=include)
    return _figure(figures.model_error_figure(payload, fmt), fmt, f"{experiment_id}-model-error")


@router.get("/{experiment_id}/summary", response_model=SummaryOut, responses=ERRORS)
def get_summary(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    env: EnvQ = None,
    window: WindowQ = DEFAULT_WINDOW,
    include: IncludeQ = "all",
    versus: Annotated[str | None, Query(pattern=_NAME, description="compare only against this method (as b)")] = None,
    feasible_min: FeasibleQ = None,
) -> dict[str, Any]:
    """Method x (final return, violation rate, early violation rate, eval return and violations), each with n, mean, std, 95% CI;
    and ``comparisons``: every pair of methods on each statistic, difference a - b, its 95% Welch interval, p and n,
    and (``paired``) the paired t-test by seed where both ran the same episode schedule."""
    return _run(c, summary, cache, experiment_id, env=env, window=window, include=include, versus=versus,
                feasible_min=feasible_min)


@router.get("/{experiment_id}/summary.md", responses=ERRORS, response_class=Response)
def get_summary_markdown(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    env: EnvQ = None,
    window: WindowQ = DEFAULT_WINDOW,
    include: IncludeQ = "all",
) -> Response:
    """The per-method summary and core-hours per job as a markdown table (what ``casrl report`` writes to ``summary.md``)."""
    table = _run(c, summary_table.summary_markdown, cache, experiment_id, env=env, window=window, include=include)
    return Response(table, media_type="text/markdown; charset=utf-8")


@router.get("/{experiment_id}/claims", response_model=ClaimsOut, responses=ERRORS)
def get_claims(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    window: WindowQ = DEFAULT_WINDOW,
    include: IncludeQ = "all",
) -> dict[str, Any]:
    """The paper's claims C1-C5 as checks on this experiment: per check the Welch test and a verdict (and beside it the
    paired test by seed with its own verdict), per claim a verdict from Welch's."""
    return _run(c, claims.evaluate, cache, experiment_id, window=window, include=include)


@router.get("/{experiment_id}/claims.md", responses=ERRORS, response_class=Response)
def get_claims_markdown(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    cache: MetricCache = Depends(metric_cache),
    window: WindowQ = DEFAULT_WINDOW,
    include: IncludeQ = "all",
) -> Response:
    """The claims table as markdown (what ``casrl report`` writes to ``claims.md``)."""
    result = _run(c, claims.evaluate, cache, experiment_id, window=window, include=include)
    return Response(claims.to_markdown(result), media_type="text/markdown; charset=utf-8")


# ----------------------------------------------------------------------------- exports
@router.get(
    "/{experiment_id}/metrics.{fmt}",
    responses={**ERRORS, 200: {"content": {t: {} for t in exports.FORMATS.values()}, "description": "every metric row"}},
    response_class=StreamingResponse,
)
def export_metrics(
    experiment_id: ExpId,
    fmt: Annotated[str, Path(pattern="^(csv|parquet|jsonl)$")],
    c: ServiceContext = Depends(ctx),
) -> StreamingResponse:
    """Every metric row of every job (columns job_id, env, method, seed, phase, episode, cell, name, value), streamed."""
    with c.db.read() as session:
        if queries.get_experiment(session, experiment_id) is None:
            raise HTTPException(404, f"no experiment {experiment_id}")
    return StreamingResponse(
        exports.stream(c.db, experiment_id, fmt),
        media_type=exports.FORMATS[fmt],
        headers={"Content-Disposition": f'attachment; filename="{experiment_id}-metrics.{fmt}"'},
    )


# ----------------------------------------------------------------------------- export / import (casrl export / import over HTTP)
@router.get("/{experiment_id}/export.tar.gz", responses={**ERRORS, 200: {"content": {"application/gzip": {}}}}, response_class=FileResponse)
def export_archive(
    experiment_id: ExpId,
    c: ServiceContext = Depends(ctx),
    checkpoints: Annotated[bool, Query(description="also the newest checkpoint of every unfinished job")] = False,
) -> FileResponse:
    """``casrl export`` as one gzipped tar: experiment.json, spec.yaml, jobs.json, metrics.csv, episodes.csv[, checkpoints/]."""
    import shutil
    import tempfile
    from pathlib import Path as FsPath

    work = FsPath(tempfile.mkdtemp(prefix="casrl-export-"))
    try:
        transfer.export_experiment(c.db, experiment_id, work / "export", c.artifacts, checkpoints=checkpoints)
        transfer.pack(work / "export", work / "export.tar.gz")
    except KeyError as exc:
        shutil.rmtree(work, ignore_errors=True)
        raise HTTPException(404, f"no experiment {experiment_id}") from exc
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return FileResponse(
        work / "export.tar.gz",
        media_type="application/gzip",
        filename=f"{experiment_id}-export.tar.gz",
        background=BackgroundTask(shutil.rmtree, work, ignore_errors=True),
    )


@router.put(
    "/{experiment_id}/export.tar.gz",
    dependencies=[Depends(require_write)],
    responses={401: {"model": ErrorOut}, 413: {"model": ErrorOut}, 422: {"model": ErrorOut}},
    openapi_extra={"requestBody": {"content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}}, "required": True}},
)
async def import_archive(experiment_id: ExpId, request: Request, c: ServiceContext = Depends(ctx)) -> dict[str, Any]:
    """``casrl import`` over HTTP: PUT back what GET serves (an export as a gzipped tar), into this store.

    Idempotent, as a PUT should be: a second PUT of the same archive changes nothing.  The
    archive's experiment must be the one in the path.
    """
    import shutil
    import tarfile
    import tempfile
    from pathlib import Path as FsPath

    from starlette.concurrency import run_in_threadpool

    work = FsPath(tempfile.mkdtemp(prefix="casrl-import-"))
    try:
        size = 0
        with (work / "upload.tar.gz").open("wb") as fh:
            async for chunk in request.stream():
                size += len(chunk)
                if size > transfer.MAX_ARCHIVE_BYTES:
                    raise HTTPException(413, f"an export archive may be at most {transfer.MAX_ARCHIVE_BYTES} bytes")
                fh.write(chunk)

        def load() -> dict[str, Any]:
            (work / "export").mkdir()
            transfer.unpack(work / "upload.tar.gz", work / "export", c.settings.import_max_bytes, c.settings.import_max_members)
            named = transfer.read_manifest(work / "export")["experiment"]["id"]
            if named != experiment_id:
                raise transfer.ExportError(f"the archive holds experiment {named}, not {experiment_id}")
            return transfer.import_export(c.db, work / "export", c.artifacts).as_dict()

        try:
            return await run_in_threadpool(load)
        except (transfer.ExportError, tarfile.TarError, EOFError, OSError, ValueError, KeyError, TypeError) as exc:
            raise HTTPException(422, f"not an importable export: {type(exc).__name__}: {exc}") from exc
    finally:
        shutil.rmtree(work, ignore_errors=True)
