"""Writing per-episode records: idempotent, one transaction per batch.

``INSERT ... ON CONFLICT DO NOTHING`` on the unique key makes a replayed episode (a job
resumed after a crash re-runs the episode that was in flight) write nothing twice, on
SQLite and PostgreSQL alike.  The metric rows, the episode row, the job's progress and
the event announcing them commit together, so a reader never sees one without the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

from sqlalchemy import Table
from sqlalchemy.orm import Session

from service.store.events import append_event
from service.store.models import PHASES, Episode, Metric

_CHUNK = 1000  # rows per statement: well under SQLite's bound-parameter limit


def _insert_ignore(session: Session, table: Table, rows: Sequence[dict[str, Any]], keys: list[str]) -> int:
    if not rows:
        return 0
    dialect = session.get_bind().dialect.name
    if dialect == "postgresql":
        from sqlalchemy.dialects.postgresql import insert
    elif dialect == "sqlite":
        from sqlalchemy.dialects.sqlite import insert
    else:  # pragma: no cover - only the two supported databases
        raise RuntimeError(f"unsupported database {dialect!r}")
    inserted = 0
    for start in range(0, len(rows), _CHUNK):
        stmt = (
            insert(table)
            .values(list(rows[start : start + _CHUNK]))
            .on_conflict_do_nothing(index_elements=keys)
            .returning(table.c.id)  # rowcount is unreliable across drivers; RETURNING lists only new rows
        )
        inserted += len(session.execute(stmt).all())
    return inserted


def _finite(value: Any) -> float | None:
    try:
        v = float(value)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _cell(record: dict[str, Any]) -> str:
    cell = record.get("cell")
    return "" if cell is None else str(cell)


def validate_record(record: dict[str, Any]) -> None:
    if record.get("phase") not in PHASES:
        raise ValueError(f"record phase must be one of {PHASES}, got {record.get('phase')!r}")
    if not isinstance(record.get("metrics"), dict):
        raise ValueError("record metrics must be a mapping of name -> float")
    int(record["episode"])


def write_records(session: Session, experiment_id: str, job_id: str, records: Sequence[dict[str, Any]]) -> int:
    """Inserts what is new in ``records``; returns the number of new metric rows."""
    for rec in records:
        validate_record(rec)
    episode_rows = [
        {
            "job_id": job_id,
            "phase": rec["phase"],
            "episode": int(rec["episode"]),
            "cell": _cell(rec),
            "params": {k: _finite(v) for k, v in (rec.get("params") or {}).items()},
        }
        for rec in records
    ]
    metric_rows = [
        {
            "job_id": job_id,
            "phase": rec["phase"],
            "episode": int(rec["episode"]),
            "cell": _cell(rec),
            "name": str(name),
            "value": _finite(value),
        }
        for rec in records
        for name, value in rec["metrics"].items()
    ]
    new_episodes = _insert_ignore(session, Episode.__table__, episode_rows, ["job_id", "phase", "episode", "cell"])
    new_metrics = _insert_ignore(
        session, Metric.__table__, metric_rows, ["job_id", "phase", "episode", "cell", "name"]
    )
    if new_episodes or new_metrics:
        append_event(
            session,
            experiment_id,
            "metrics",
            {
                "records": [
                    {
                        "phase": rec["phase"],
                        "episode": int(rec["episode"]),
                        "cell": rec.get("cell"),
                        "metrics": {k: _finite(v) for k, v in rec["metrics"].items()},
                    }
                    for rec in records
                ],
                "new_rows": new_metrics,
            },
            job_id=job_id,
        )
    return new_metrics
