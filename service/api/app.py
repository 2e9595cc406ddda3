"""The FastAPI application: ``create_app(settings)``.

At start-up it migrates the database (``alembic upgrade head``), makes sure the
artifact store answers, and starts a reaper thread, so a deployment whose workers all
died still has its lost jobs detected and re-enqueued.
"""

from __future__ import annotations

import logging
import math
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from service.api.context import ServiceContext
from service.api.routes import catalog, dashboard, events, experiments, health, jobs, results
from service.api.routes.experiments import SpecRejected
from service.api.schemas import ErrorOut
from service.core.db import migrate
from service.core.settings import Settings, get_settings

log = logging.getLogger("casrl.service")


def _text(value: str) -> str:
    """A string UTF-8 can carry: a lone surrogate (``"\\ud800"`` in the request) is echoed as the
    escape the client sent, instead of failing the whole response with UnicodeEncodeError."""
    try:
        value.encode("utf-8")
        return value
    except UnicodeEncodeError:
        return value.encode("utf-8", "backslashreplace").decode("utf-8")


def _finite_json(value: Any) -> Any:
    """``value`` as JSON that can be rendered: every non-finite float as a string, every string
    (keys included) encodable as UTF-8.  An error body must never turn into a 500.

    Starlette renders with ``allow_nan=False``, so an error echoing ``input: inf`` used to
    turn the 422 into a 500 (and break the keep-alive connection it was sent on); one
    echoing a lone surrogate (``"name": "\\ud800"``) did the same.
    """
    if isinstance(value, float) and not math.isfinite(value):
        return repr(value)
    if isinstance(value, str):
        return _text(value)
    if isinstance(value, dict):
        return {_text(k) if isinstance(k, str) else k: _finite_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite_json(v) for v in value]
    return value


def _unavailable(dependency: str, exc: BaseException) -> JSONResponse:
    """503 naming the dependency that failed: the request may succeed once it is back."""
    from service.core.db import describe

    log.warning("%s unavailable: %s", dependency, describe(exc))
    return JSONResponse(
        status_code=503,
        content=_finite_json({"detail": f"{dependency} unavailable: {describe(exc)}", "dependency": dependency}),
        headers={"Retry-After": "5"},
    )


def _message(errors: list[dict]) -> str:
    """``seeds: Input should be greater than 0; ...``: every error names its field."""
    parts = []
    for err in errors:
        loc = [str(p) for p in err.get("loc", ()) if p not in ("body",)]
        parts.append(f"{'.'.join(loc) or 'body'}: {err.get('msg', 'invalid')}")
    return "; ".join(parts)


def _announce(ctx: ServiceContext) -> Any:
    """Records this deployment's artifact root, prints its identity and announces it in Redis."""
    from service.core.presence import Beacon
    from service.core.queue import register_deployment
    from service.core.identity import adopt_artifact_root, redact

    settings = ctx.settings
    ident = adopt_artifact_root(ctx.db, settings.resolved_artifact_url)
    if ident.artifact_url != settings.resolved_artifact_url:
        log.error("this API's artifact root %s is not the deployment's %s: checkpoint links will be wrong",
                  settings.resolved_artifact_url, ident.artifact_url)
    log.info("store %s  namespace %s  artifacts %s  redis %s", redact(settings.resolved_database_url),
             ident.namespace, ident.artifact_url, redact(settings.redis_url))
    beacon = Beacon(lambda: register_deployment(ctx.queue.redis, ident.namespace, {"artifact_url": ident.artifact_url}))
    beacon.start()
    return beacon


def create_app(settings: Settings | None = None, *, reaper: bool | None = None) -> FastAPI:
    settings = settings or get_settings()
    ctx = ServiceContext(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        migrate(ctx.db.engine)
        beacon = _announce(ctx)
        if not settings.auth_enabled:
            log.warning("no API key configured (CASRL_API_KEYS): writes are open, serving on 127.0.0.1 only")
        thread = None
        if reaper if reaper is not None else settings.api_reaper:
            from service.core.reaper import ReaperThread

            thread = ReaperThread(settings, ctx.db, ctx.queue)
            thread.start()
        try:
            yield
        finally:
            beacon.halt()
            if thread is not None:
                thread.halt()

    app = FastAPI(
        title="casrl experiment service",
        version="0.1.0",
        description=(
            "Submit experiments (environments x methods x seeds) for the casrl library, follow their "
            "jobs and read their metrics. Writes need an API key when CASRL_API_KEYS is set."
        ),
        lifespan=lifespan,
        responses={400: {"model": ErrorOut, "description": "malformed request (e.g. a body that is not JSON)"}},
    )
    app.state.ctx = ctx

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = _finite_json(jsonable_encoder(exc.errors()))
        return JSONResponse(status_code=422, content={"detail": errors, "message": _message(errors)})

    @app.exception_handler(SpecRejected)
    async def _rejected(request: Request, exc: SpecRejected) -> JSONResponse:
        err = exc.error
        detail = [{"loc": ["body", *err.field.split(".")], "msg": err.message, "type": "value_error"}]
        return JSONResponse(status_code=422,
                            content=_finite_json({"detail": detail, "message": f"{err.field}: {err.message}"}))

    # an outage of a dependency is a 503 that names it, not a plain-text 500
    for db_error in (OperationalError, InterfaceError):
        app.add_exception_handler(db_error, lambda request, exc: _unavailable("database", exc))

    @app.exception_handler(DBAPIError)
    async def _db_error(request: Request, exc: DBAPIError) -> JSONResponse:
        if exc.connection_invalidated:
            return _unavailable("database", exc)
        raise exc

    for redis_error in (RedisConnectionError, RedisTimeoutError):
        app.add_exception_handler(redis_error, lambda request, exc: _unavailable("redis", exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        if exc.status_code == 405:
            # Starlette lists only the first matching route's methods; list every one
            methods: set[str] = set()
            for route in app.router.routes:
                if isinstance(route, APIRoute) and route.matches(request.scope)[0] != Match.NONE:
                    methods |= route.methods or set()
            headers["Allow"] = ", ".join(sorted(methods))
        return JSONResponse(status_code=exc.status_code, content=_finite_json({"detail": exc.detail}), headers=headers)

    app.include_router(experiments.router)
    app.include_router(jobs.router)
    app.include_router(health.router)
    app.include_router(catalog.router)
    app.include_router(results.router)
    app.include_router(events.router)
    app.include_router(dashboard.router)
    app.mount("/dashboard", StaticFiles(directory=dashboard.DASHBOARD_DIR), name="dashboard")
    return app
