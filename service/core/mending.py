"""A replay that disagrees with the stored record mends it instead of joining two runs.

Rows are keyed by ``(job, phase, episode, cell, name)`` and a replayed episode normally
writes nothing: on the same kind of host the replay reproduces the stored values bit for
bit.  On a host whose math kernels round differently it does not, and the retry's
trajectory parts from the stored one.  Keeping the stored rows then would leave the job's
record as the first run's rows up to where it stopped and the retry's after that: two
runs joined at the restart.  So a fenced batch (one written by the job's current
execution) is compared with what is stored first:

* every replayed value equal (NULL equals NULL, i.e. NaN equals NaN; timing metrics,
  ``casrl.sinks.TIMING_METRICS``, are not compared: they measure the host, not the run):
  nothing changes;
* otherwise the first differing episode in schedule order is the divergence point.
  Every stored row of the job from there on (that episode, the later ones, the later
  phases: all the parted trajectory wrote) moves to ``superseded_metrics`` /
  ``superseded_episodes`` under one ``mend_id``, with the attempt that wrote it, the
  attempt that replaced it and when; the batch is then written as new rows, and a
  ``job.record_diverged`` event says where, on which attempt, and how many rows moved.

All of it runs in the batch's own fenced transaction (``records.write_records``), so a
superseded execution can neither write nor archive, and readers see the old record or
the mended one, never half of each.  Rows before the divergence point are kept: they
were compared equal, or were not replayed at all (the retry resumed from a checkpoint
that covers them), and either way they are the history the retry continues.

A write without an attempt (a tool, a test) is no execution of the job: it has no
trajectory to continue, and keeps first-write-wins.  An import mends a job's record the
same way only where it takes that job's record from the export
(``service.results.transfer``).
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import ColumnElement, and_, delete, func, insert, or_, select, update
from sqlalchemy.orm import Session

from casrl.run import PHASES
from casrl.sinks import TIMING_METRICS
from service.core.events import append_event
from service.core.models import Episode, Job, Metric, SupersededEpisode, SupersededMetric
from service.core.types import utcnow

log = logging.getLogger(__name__)

#: the event a mended record is announced with (payload: see ``event_payload``)
DIVERGED_EVENT = "job.record_diverged"

#: (phase, episode, cell, name): one stored metric value
MetricKey = tuple[str, int, str, str]

_CHUNK = 1000  # rows per statement: well under SQLite's bound-parameter limit


def schedule_position(phase: str, episode: int) -> tuple[int, int]:
    """Where an episode stands in its run's schedule, as a sort key.

    ``casrl.run.build_schedule`` (read by ``workers/plan.py``) emits the phases in
    ``PHASES`` order and, within a phase, episodes by increasing index; evaluation indexes
    count on across the grid cells.  So (the phase's rank, the index) sorts exactly like
    the schedule, and the cell never decides an order.
    """
    return PHASES.index(phase), int(episode)


def from_position(table: Any, phase: str, episode: int) -> ColumnElement[bool]:
    """SQL for "at or after (phase, episode) in schedule order" on a table with phase and episode columns."""
    later = PHASES[PHASES.index(phase) + 1 :]
    return or_(table.c.phase.in_(later), and_(table.c.phase == phase, table.c.episode >= int(episode)))


def compared(name: str) -> bool:
    """Whether a metric decides if a replay diverged: timing depends on the host's speed, not the run."""
    return name not in TIMING_METRICS


@dataclass(frozen=True)
class Divergence:
    """The first replayed value that differs from the stored one (in schedule order)."""

    phase: str
    episode: int
    cell: str
    name: str
    stored: float | None
    replayed: float | None

    @property
    def order(self) -> tuple[int, int, str, str]:
        return (*schedule_position(self.phase, self.episode), self.cell, self.name)


@dataclass(frozen=True)
class Mend:
    """What one mend moved to the archive."""

    mend_id: str
    divergence: Divergence
    attempt: int
    metric_rows: int
    episode_rows: int
    #: the attempts that wrote the archived rows (None: rows whose writer is not known)
    replaced_attempts: tuple[int | None, ...]


def _stored_values(session: Session, job_id: str, keys: set[tuple[str, int, str]]) -> dict[MetricKey, float | None]:
    """The stored values of the job's metric rows at ``keys`` (phase, episode, cell): one indexed read."""
    phases = sorted({k[0] for k in keys})
    episodes = sorted({k[1] for k in keys})
    rows = session.execute(
        select(Metric.phase, Metric.episode, Metric.cell, Metric.name, Metric.value).where(
            Metric.job_id == job_id, Metric.phase.in_(phases), Metric.episode.in_(episodes)
        )
    )
    out: dict[MetricKey, float | None] = {}
    for phase, episode, cell, name, value in rows:
        if (phase, int(episode), cell or "") in keys:
            out[(phase, int(episode), cell or "", name)] = value
    return out


def find_divergence(session: Session, job_id: str, metric_rows: Sequence[dict[str, Any]]) -> Divergence | None:
    """The earliest replayed row of the batch whose value differs from the stored one, or None.

    ``metric_rows`` are the batch's rows as ``write_records`` inserts them (values already
    finite or None).  Equality is exact: the same run on the same kind of host reproduces
    every bit, and None (a non-finite value) equals None.  A name stored on one side only
    decides nothing; it is inserted (or archived) with the rest.
    """
    if not metric_rows:
        return None
    stored = _stored_values(session, job_id, {(r["phase"], int(r["episode"]), r["cell"]) for r in metric_rows})
    if not stored:
        return None
    found = []
    for r in metric_rows:
        key = (r["phase"], int(r["episode"]), r["cell"], r["name"])
        if compared(r["name"]) and key in stored and stored[key] != r["value"]:
            found.append(Divergence(r["phase"], int(r["episode"]), r["cell"], r["name"], stored[key], r["value"]))
    return min(found, key=lambda d: d.order, default=None)


def _insert_chunks(session: Session, model: Any, rows: list[dict[str, Any]]) -> None:
    for start in range(0, len(rows), _CHUNK):
        session.execute(insert(model), rows[start : start + _CHUNK])


#: archive rows already kept elsewhere (an imported archive): (phase, episode, cell, name, value) for metrics,
#: (phase, episode, cell, None, None) for episodes
Kept = frozenset[tuple[str, int, str, str | None, float | None]]


#: per live table: its archive, the columns a row carries besides its key, and the part of ``Kept``'s tuple they fill
_ARCHIVES: dict[Any, tuple[Any, tuple[str, ...], tuple[str, ...]]] = {
    Metric: (SupersededMetric, ("name", "value"), ("name", "value")),
    Episode: (SupersededEpisode, ("params", "created_at"), ()),
}


def _move(
    session: Session, live: Any, job_id: str, d: Divergence, mend_id: str, attempt: int, now: Any, kept: Kept
) -> list[int | None]:
    """Deletes the job's rows of ``live`` from ``d`` on and archives exactly the rows deleted; returns their writers.

    DELETE ... RETURNING first, then the insert of what it returned: a row that commits
    between two statements can never be deleted without being archived.  A row the
    archive already holds (``kept``: for a metric its very value, for an episode its key)
    is not archived twice.
    """
    archive, extra, kept_by = _ARCHIVES[live]
    cols = ("phase", "episode", "cell", *extra, "attempt")
    gone = session.execute(
        delete(live)
        .where(live.job_id == job_id, from_position(live.__table__, d.phase, d.episode))
        .returning(*(getattr(live, c) for c in cols))
    ).all()
    rows = []
    for values in gone:
        row = dict(zip(cols, values))
        row.update(episode=int(row["episode"]), cell=row["cell"] or "")
        if "params" in row:
            row["params"] = row["params"] or {}
        key = (row["phase"], row["episode"], row["cell"], *(row[c] for c in kept_by))
        if (*key, None, None)[:5] not in kept:
            rows.append({"job_id": job_id, "mend_id": mend_id, **row, "superseded_by": attempt, "superseded_at": now})
    _insert_chunks(session, archive, rows)
    return [values[-1] for values in gone]


def recount_superseded(session: Session, job_id: str) -> int:
    """``jobs.superseded_rows`` from the archive itself (so the counter can never drift); returns it."""
    n = int(session.scalar(select(func.count()).select_from(SupersededMetric).where(SupersededMetric.job_id == job_id)) or 0)
    session.execute(update(Job).where(Job.id == job_id).values(superseded_rows=n))
    return n


def archive_from(session: Session, job_id: str, divergence: Divergence, attempt: int, kept: Kept = frozenset()) -> Mend:
    """Moves every stored row of the job from ``divergence`` on (schedule order) to the archive.

    ``kept``: rows the archive holds already (see ``_move``); they leave the
    record without a second copy.
    """
    mend_id, now = uuid.uuid4().hex, utcnow()
    metric_writers = _move(session, Metric, job_id, divergence, mend_id, attempt, now, kept)
    episode_writers = _move(session, Episode, job_id, divergence, mend_id, attempt, now, kept)
    recount_superseded(session, job_id)
    replaced = tuple(sorted(set(metric_writers) | set(episode_writers), key=lambda a: (a is None, a or 0)))
    return Mend(mend_id, divergence, attempt, len(metric_writers), len(episode_writers), replaced)


def event_payload(mend: Mend, reason: str | None = None) -> dict[str, Any]:
    """The ``job.record_diverged`` payload: where, which value, on which attempt, what moved (and why, for an import)."""
    d = mend.divergence
    extra = {"reason": reason} if reason else {}
    return {
        **extra,
        "phase": d.phase,
        "episode": d.episode,
        "cell": d.cell or None,
        "metric": d.name,
        "stored": d.stored,
        "replayed": d.replayed,
        "attempt": mend.attempt,
        "replaced_attempts": list(mend.replaced_attempts),
        "metric_rows_archived": mend.metric_rows,
        "episode_rows_archived": mend.episode_rows,
        "mend_id": mend.mend_id,
    }


def mend_if_diverged(
    session: Session, experiment_id: str, job_id: str, metric_rows: Sequence[dict[str, Any]], attempt: int,
    kept: Kept = frozenset(), reason: str | None = None,
) -> Mend | None:
    """Compares a fenced batch with the stored rows; on a divergence, archives from it on and records the event.

    Must run inside the batch's transaction, after its fence and before its inserts, so
    the event's ``seq`` precedes the batch's ``metrics`` event (the results cache drops
    the superseded values on the first and takes the new ones from the second).  An
    import that takes a job's record from an export uses it too (``kept``, ``reason``).
    """
    divergence = find_divergence(session, job_id, metric_rows)
    if divergence is None:
        return None
    mend = archive_from(session, job_id, divergence, attempt, kept)
    append_event(session, experiment_id, DIVERGED_EVENT, event_payload(mend, reason), job_id=job_id)
    log.warning(
        "job %s attempt %d: the replay of %s %d%s differs from the stored record (%s: %r stored, %r now); "
        "%d metric and %d episode rows from there on moved to the archive (mend %s)",
        job_id, attempt, divergence.phase, divergence.episode, f" cell {divergence.cell}" if divergence.cell else "",
        divergence.name, divergence.stored, divergence.replayed, mend.metric_rows, mend.episode_rows, mend.mend_id,
    )
    return mend
