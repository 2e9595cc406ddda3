"""Writing per-episode records: idempotent, one transaction per batch.

``INSERT ... ON CONFLICT DO NOTHING`` on the unique key makes a replayed episode (a job
resumed after a crash re-runs the episode that was in flight) write nothing twice, on
SQLite and PostgreSQL alike.  The metric rows, the episode row, the job's progress and
the event announcing them commit together, so a reader never sees one without the other.

With ``attempt`` the batch is fenced (``service.core.fencing``): a stale execution's
rows are refused.  A fenced batch is also compared with the rows it replays: if a
replayed value differs (a retry on another kind of host took another trajectory), the
stored rows from the first differing episode on are archived and the batch's rows take
their place (``service.core.mending``), so the record stays one run's history.  Each
row carries the attempt that wrote it.  ``jobs.episodes_done`` is recounted from the
stored episode rows in the same transaction, so it never lags what is stored.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from sqlalchemy import Table, func, select, update
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.core.events import append_event
from service.core.fencing import fence
from service.core.mending import mend_if_diverged
from service.core.models import Episode, Job, Metric
from service.core.types import finite_or_none

#: (phase, episode, cell) with cell '' when the record has none: one stored episode
EpisodeKey = tuple[str, int, str]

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


def _cell(record: dict[str, Any]) -> str:
    cell = record.get("cell")
    return "" if cell is None else str(cell)


def validate_record(record: dict[str, Any]) -> None:
    if record.get("phase") not in PHASES:
        raise ValueError(f"record phase must be one of {PHASES}, got {record.get('phase')!r}")
    if not isinstance(record.get("metrics"), dict):
        raise ValueError("record metrics must be a mapping of name -> float")
    int(record["episode"])


def write_records(
    session: Session, experiment_id: str, job_id: str, records: Sequence[dict[str, Any]], attempt: int | None = None
) -> int:
    """Inserts what is new in ``records``; returns the number of new metric rows.

    ``attempt``: refuse the batch (``Superseded``) unless it is the job's current execution,
    and mend the record if the batch's replayed rows differ from the stored ones.
    """
    for rec in records:
        validate_record(rec)
    if attempt is not None:
        fence(session, job_id, attempt)
    episode_rows = [
        {
            "job_id": job_id,
            "phase": rec["phase"],
            "episode": int(rec["episode"]),
            "cell": _cell(rec),
            "params": {k: finite_or_none(v) for k, v in (rec.get("params") or {}).items()},
            "attempt": attempt,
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
            "value": finite_or_none(value),
            "attempt": attempt,
        }
        for rec in records
        for name, value in rec["metrics"].items()
    ]
    mended = mend_if_diverged(session, experiment_id, job_id, metric_rows, attempt) if attempt is not None else None
    new_episodes = _insert_ignore(session, Episode.__table__, episode_rows, ["job_id", "phase", "episode", "cell"])
    new_metrics = _insert_ignore(
        session, Metric.__table__, metric_rows, ["job_id", "phase", "episode", "cell", "name"]
    )
    if new_episodes or mended is not None:  # a mend may have archived more episodes than the batch brings back
        recount_episodes(session, job_id)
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
                        "metrics": {k: finite_or_none(v) for k, v in rec["metrics"].items()},
                    }
                    for rec in records
                ],
                "new_rows": new_metrics,
            },
            job_id=job_id,
        )
    return new_metrics


def recount_episodes(session: Session, job_id: str) -> int:
    """``jobs.episodes_done`` from the stored episode rows, so it never lags (or outlives) them; returns it."""
    done = int(session.scalar(select(func.count()).select_from(Episode).where(Episode.job_id == job_id)) or 0)
    session.execute(update(Job).where(Job.id == job_id).values(episodes_done=done))
    return done


def stored_episode_keys(session: Session, job_id: str) -> set[EpisodeKey]:
    """Every (phase, episode, cell) of the job that the store holds."""
    rows = session.execute(select(Episode.phase, Episode.episode, Episode.cell).where(Episode.job_id == job_id)).all()
    return {(r[0], int(r[1]), r[2] or "") for r in rows}


def stored_summary(session: Session, job_id: str) -> dict[str, Any]:
    """Per phase: episodes stored, mean return and mean violation rate, from the rows.

    The same shape as the library's run summary, but over every stored episode, so a
    resumed job's summary covers the episodes before the resume too.
    """
    counts = dict(
        session.execute(
            select(Episode.phase, func.count()).where(Episode.job_id == job_id).group_by(Episode.phase)
        ).all()
    )
    means = {
        (r[0], r[1]): r[2]
        for r in session.execute(
            select(Metric.phase, Metric.name, func.avg(Metric.value))
            .where(Metric.job_id == job_id, Metric.name.in_(("return", "violation_rate")))
            .group_by(Metric.phase, Metric.name)
        ).all()
    }
    out: dict[str, Any] = {}
    for phase in PHASES:
        ret, viol = means.get((phase, "return")), means.get((phase, "violation_rate"))
        out[phase] = {
            "episodes": int(counts.get(phase, 0)),
            "return": None if ret is None else float(ret),
            "violation_rate": None if viol is None else float(viol),
        }
    return out
