"""Reachability of everything the service depends on."""

from __future__ import annotations

from fastapi import APIRouter, Depends, Response
from sqlalchemy import text

from service.api.context import ServiceContext
from service.api.deps import ctx
from service.api.schemas import Check, HealthOut
from service.core.identity import load_identity, redact

router = APIRouter(tags=["health"])


def _check(fn) -> Check:  # type: ignore[no-untyped-def]
    try:
        fn()
        return Check(ok=True)
    except Exception as exc:  # noqa: BLE001 - any failure is the answer
        return Check(ok=False, error=f"{type(exc).__name__}: {exc}"[:500])


@router.get("/health", response_model=HealthOut, responses={503: {"model": HealthOut, "description": "degraded"}})
def health(response: Response, c: ServiceContext = Depends(ctx)) -> HealthOut:
    """200 when Redis, the database and the artifact store all answer; 503 otherwise.

    Also which deployment this is: the store identity, its queue namespace, the artifact
    root and the database (a worker must name the same ones to serve it).
    """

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
    store_id = None
    if database.ok:
        try:
            store_id = load_identity(c.db).id
        except Exception:  # noqa: BLE001 - an unmigrated database has no identity yet
            store_id = None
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
        store_id=store_id,
        queue_namespace=c.queue.namespace if redis.ok else None,
        artifact_root=c.settings.resolved_artifact_url,
        database_url=redact(c.settings.resolved_database_url),
    )
