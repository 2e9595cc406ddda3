"""Reachability of everything the service depends on."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from sqlalchemy import text

from service.api.context import ServiceContext
from service.api.deps import ctx
from service.api.schemas import Check, HealthOut

router = APIRouter(tags=["health"])


def _check(fn) -> Check:  # type: ignore[no-untyped-def]
    try:
        fn()
        return Check(ok=True)
    except Exception as exc:  # noqa: BLE001 - any failure is the answer
        return Check(ok=False, error=f"{type(exc).__name__}: {exc}"[:500])


@router.get("/health", response_model=HealthOut, responses={503: {"model": HealthOut, "description": "degraded"}})
def health(response: Response, c: ServiceContext = Depends(ctx)) -> HealthOut:
    """200 when Redis, the database and the artifact store all answer; 503 otherwise."""

    def db() -> None:
        with c.db.read() as session:
            session.execute(text("SELECT 1"))

    redis = _check(c.queue.ping)
    database = _check(db)
    store = _check(c.artifacts.check)
    workers = 0
    if redis.ok:
        try:
            workers = c.queue.worker_count()
        except Exception:  # noqa: BLE001
            workers = 0
    ok = redis.ok and database.ok and store.ok
    if not ok:
        response.status_code = 503
    return HealthOut(
        status="ok" if ok else "degraded",
        redis=redis,
        database=database,
        store=store,
        workers=workers,
        auth=c.settings.auth_enabled,
    )
