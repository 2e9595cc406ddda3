"""Reachability of everything the service depends on, judged by what the service must do with it.

The database must take a write, not only answer a read: a read-only server or a SQLite
file on a full disk answers ``SELECT 1`` while every submission and every metric batch
fails.  The artifact store must take a file and give it back; the probe file is removed
whether that worked or not, so a full store is not littered with one empty file per call.
"""

from __future__ import annotations

import uuid

from fastapi import APIRouter, Depends, Response

from service.api.context import ServiceContext
from service.api.deps import ctx
from service.api.schemas import Check, HealthOut
from service.core.artifacts import ArtifactStore
from service.core.identity import load_identity, redact

router = APIRouter(tags=["health"])


def _check(fn) -> Check:  # type: ignore[no-untyped-def]
    try:
        fn()
        return Check(ok=True)
    except Exception as exc:  # noqa: BLE001 - any failure is the answer
        return Check(ok=False, error=f"{type(exc).__name__}: {exc}"[:500])


def probe_store(store: ArtifactStore) -> None:
    """Raises unless a small file can be written to the artifact root and read back.

    Written straight under its own unique name (no temporary-then-move, so there is one
    name to clean up) and deleted in every case, also when the write failed half-way.
    """
    path = store.path(f"health-probe-{uuid.uuid4().hex}")
    payload = b"ok"
    try:
        with store.fs.open(path, "wb") as fh:
            fh.write(payload)
        with store.fs.open(path, "rb") as fh:
            if fh.read() != payload:
                raise OSError("artifact store read back something else")
    finally:
        try:
            store.fs.rm(path)
        except FileNotFoundError:
            pass


@router.get("/health", response_model=HealthOut, responses={503: {"model": HealthOut, "description": "degraded"}})
def health(response: Response, c: ServiceContext = Depends(ctx)) -> HealthOut:
    """200 when Redis answers, the database takes a write and the artifact store takes a file; 503 otherwise.

    Also which deployment this is: the store identity, its queue namespace, the artifact
    root and the database (a worker must name the same ones to serve it).
    """

    redis = _check(c.queue.ping)
    database = _check(lambda: c.db.probe_write(c.settings.health_min_free_bytes))
    store = _check(lambda: probe_store(c.artifacts))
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
