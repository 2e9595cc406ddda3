"""The per-experiment event log that live views (SSE) follow.

Every event gets ``seq``, a per-experiment number handed out by incrementing
``experiments.event_seq`` in the same transaction that writes the change.  The
increment locks the experiment's row until commit, so events of one experiment commit
in ``seq`` order and a reader resuming from ``Last-Event-ID`` (a ``seq``) can never
skip one that commits late.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import insert, select, update
from sqlalchemy.orm import Session

from service.core.models import Event, Experiment
from service.core.types import utcnow


def append_events(
    session: Session, experiment_id: str, events: Sequence[tuple[str | None, str, dict[str, Any]]]
) -> int:
    """Appends ``(job_id, kind, payload)`` events; returns the last seq (0 if none)."""
    if not events:
        return 0
    last = session.execute(
        update(Experiment)
        .where(Experiment.id == experiment_id)
        .values(event_seq=Experiment.event_seq + len(events))
        .returning(Experiment.event_seq)
    ).scalar_one()
    first = last - len(events) + 1
    now = utcnow()
    rows = [
        {
            "experiment_id": experiment_id,
            "seq": first + i,
            "job_id": job_id,
            "kind": kind,
            "payload": payload,
            "created_at": now,
        }
        for i, (job_id, kind, payload) in enumerate(events)
    ]
    for start in range(0, len(rows), 1000):
        session.execute(insert(Event), rows[start : start + 1000])
    return last


def append_event(
    session: Session, experiment_id: str, kind: str, payload: dict[str, Any], job_id: str | None = None
) -> int:
    return append_events(session, experiment_id, [(job_id, kind, payload)])


def events_after(session: Session, experiment_id: str, after_seq: int = 0, limit: int = 500) -> list[Event]:
    """Events with ``seq > after_seq`` in order: what an SSE stream sends after Last-Event-ID."""
    return list(
        session.scalars(
            select(Event)
            .where(Event.experiment_id == experiment_id, Event.seq > after_seq)
            .order_by(Event.seq)
            .limit(limit)
        )
    )
