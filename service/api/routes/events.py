"""Live progress: the experiment's event log as server-sent events.

Each event's SSE ``id`` is its per-experiment ``seq``.  ``seq`` is gap-free and commits
in order (see :mod:`service.core.events`), so a client that reconnects with
``Last-Event-ID: <seq>`` (browsers do this by themselves) gets exactly the events it
missed, none twice.  The log lives in the database, so the stream is a poll of
``events_after``: any API process serves any client, with no broker in between.
"""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, HTTPException, Path, Query, Request
from sse_starlette import EventSourceResponse, ServerSentEvent
from starlette.concurrency import run_in_threadpool

from service.api.context import ServiceContext
from service.api.deps import EXPERIMENT_ID, ctx
from service.api.schemas import ErrorOut
from service.core import queries
from service.core.events import events_after
from service.core.models import TERMINAL_STATUSES

router = APIRouter(prefix="/experiments", tags=["live"])

ExpId = Annotated[str, Path(pattern=EXPERIMENT_ID, description="an experiment id")]
POLL_S = 0.5
PAGE = 200
PING_S = 15
RETRY_MS = 2000


def _event_data(ev: Any) -> str:
    return json.dumps(
        {
            "seq": ev.seq,
            "kind": ev.kind,
            "job_id": ev.job_id,
            "payload": ev.payload,
            "created_at": ev.created_at.isoformat() if ev.created_at else None,
        },
        separators=(",", ":"),
    )


def _start(last_event_id: str | None, after: int) -> int:
    """``Last-Event-ID`` (a reconnect) wins over ``?after=`` (the first connection)."""
    if last_event_id is None or not last_event_id.strip():
        return after
    try:
        value = int(last_event_id.strip())
    except ValueError as exc:
        raise HTTPException(400, f"Last-Event-ID must be an event seq (an integer), got {last_event_id!r}") from exc
    if not 0 <= value <= 2**62:
        raise HTTPException(400, "Last-Event-ID must be an event seq in [0, 2^62]")
    return value


@router.get(
    "/{experiment_id}/events",
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "an SSE stream; event ids are seq"},
        400: {"model": ErrorOut},
        404: {"model": ErrorOut},
    },
    response_class=EventSourceResponse,
)
async def stream_events(
    experiment_id: ExpId,
    request: Request,
    c: ServiceContext = Depends(ctx),
    after: Annotated[int, Query(ge=0, le=2**62, description="start after this seq (0: from the beginning)")] = 0,
    until: Annotated[
        str | None, Query(pattern="^done$", description="'done': send a final 'done' event and close once every job has ended")
    ] = None,
    from_: Annotated[
        str, Query(alias="from", pattern="^(start|now)$", description="now: only events after the latest (ignores after=)")
    ] = "start",
    last_event_id: Annotated[str | None, Header(alias="Last-Event-ID", max_length=32)] = None,
) -> EventSourceResponse:
    """Job status changes (``job.status``), per-episode metrics (``metrics``) and ``experiment.created``, in seq order."""

    def latest() -> int | None:
        with c.db.read() as session:
            return queries.event_seq(session, experiment_id)

    seq_now = await run_in_threadpool(latest)
    if seq_now is None:
        raise HTTPException(404, f"no experiment {experiment_id}")
    start = _start(last_event_id, seq_now if from_ == "now" else after)

    def fetch(since: int) -> tuple[list[Any], str | None]:
        with c.db.read() as session:
            # the status first: a final transition commits with its event, so every event
            # of an ended experiment is visible to the read that follows
            status = queries.experiment_progress(session, experiment_id).status if until else None
            return events_after(session, experiment_id, since, limit=PAGE), status

    async def generate() -> AsyncIterator[ServerSentEvent]:
        last = start
        yield ServerSentEvent(comment=f"experiment {experiment_id} after seq {last}", retry=RETRY_MS)
        while True:
            events, status = await run_in_threadpool(fetch, last)
            for ev in events:
                last = ev.seq
                yield ServerSentEvent(data=_event_data(ev), event=ev.kind, id=str(ev.seq))
            if len(events) == PAGE:
                continue
            if until and status in TERMINAL_STATUSES:
                # events of the final transition commit with it, so none can follow: close
                yield ServerSentEvent(data=json.dumps({"status": status, "seq": last}), event="done")
                return
            if await request.is_disconnected():
                return
            await asyncio.sleep(POLL_S)

    return EventSourceResponse(generate(), ping=PING_S, headers={"Cache-Control": "no-store", "X-Accel-Buffering": "no"})
