"""``casrl import``: an export loaded into any store in one transaction, idempotently (see the package's
docstring): first-write-wins on every row, except a record the export finished or mended, which the
store takes from the export as a diverged replay would."""

from __future__ import annotations

import json
import re
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from sqlalchemy import Table, insert, select, update
from sqlalchemy.orm import Session

from casrl.checkpoint import CorruptCheckpoint, decode_state
from casrl.run import PHASES
from service.core.artifacts import ArtifactStore
from service.core.checkpoints import CHECKPOINT_NAME
from service.core.db import Database
from service.core.events import append_event, append_events
from service.core.mending import Kept, mend_if_diverged, recount_superseded
from service.core.models import Episode, Experiment, Job, Metric, SupersededEpisode, SupersededMetric
from service.core.records import recount_episodes
from service.core.types import utcnow
from service.results import exports
from service.results.transfer.checks import check_configs
from service.results.transfer.layout import (
    CHUNK, EPISODE_COLUMNS, SUPERSEDED_EPISODE_COLUMNS, SUPERSEDED_EPISODES, SUPERSEDED_METRIC_COLUMNS,
    SUPERSEDED_METRICS, ExportError, parse_time,
)
from service.results.transfer.reading import Export, csv_rows, open_export

@dataclass
class ImportResult:
    experiment_id: str
    created: bool = False
    jobs_added: int = 0
    jobs_updated: int = 0
    metric_rows_added: int = 0
    episode_rows_added: int = 0
    checkpoints_added: int = 0
    checkpoints_refused: list[str] = field(default_factory=list)
    #: archive rows (service.core.mending) added: metric rows, episode rows
    superseded_rows_added: int = 0
    #: existing jobs whose record was taken from the export: the store's rows from the first difference on archived
    records_mended: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def _insert_ignore(session: Session, table: Table, rows: list[dict[str, Any]], keys: list[str]) -> list[tuple[Any, ...]]:
    """INSERT ... ON CONFLICT DO NOTHING; returns the key columns of the rows that were new."""
    if not rows:
        return []
    if session.get_bind().dialect.name == "postgresql":
        from sqlalchemy.dialects.postgresql import insert as dialect_insert
    else:
        from sqlalchemy.dialects.sqlite import insert as dialect_insert
    stmt = dialect_insert(table).values(rows).on_conflict_do_nothing(index_elements=keys).returning(*(table.c[k] for k in keys))
    return [tuple(r) for r in session.execute(stmt).all()]


def _job_row(exp_id: str, j: dict[str, Any]) -> dict[str, Any]:
    status, error = j["status"], j.get("error")
    if status in ("queued", "running"):
        status = "cancelled"
        error = f"imported while {j['status']}: submit the spec again (or retry the job) to resume it"
    now = utcnow()
    return {
        "id": j["id"],
        "experiment_id": exp_id,
        "key": f"{exp_id}/{j['env']}/{j['method']}/{j['seed']}",
        "env": j["env"],
        "method": j["method"],
        "seed": int(j["seed"]),
        "run_spec": j["run_spec"],
        "run_key": j.get("run_key"),
        # the configuration it was planned with; an export whose config is only today's reading is left out
        "config": j.get("config") if j.get("config_matches_run_key", True) else None,
        "queue": j.get("queue") or "cpu",
        "timeout_s": int(j.get("timeout_s") or 7 * 24 * 3600),
        "status": status,
        "attempt": int(j.get("attempt") or 1),
        "max_attempts": int(j.get("max_attempts") or 3),
        "lost_count": int(j.get("lost_count") or 0),
        "episodes_done": int(j.get("episodes_done") or 0),
        "episodes_total": j.get("episodes_total"),
        "current_phase": j.get("current_phase"),
        "current_episode": j.get("current_episode"),
        "cancel_requested": False,
        "error": error,
        "traceback": j.get("traceback"),
        "summary": j.get("summary"),
        "created_at": parse_time(j.get("created_at")) or now,
        "started_at": parse_time(j.get("started_at")),
        "finished_at": parse_time(j.get("finished_at")) or (now if status != j["status"] else None),
        "updated_at": now,
    }


def import_export(db: Database, root: Path, artifacts: ArtifactStore | None = None) -> ImportResult:
    """Load the export in ``root`` into ``db`` (one transaction); checkpoints into ``artifacts``."""
    exp_data = open_export(root)
    check_configs(exp_data)  # before anything is written: the checks POST /experiments applies
    exp_id = exp_data.experiment_id
    result = ImportResult(exp_id)
    jobs_by_id = {j["id"]: j for j in exp_data.jobs}
    with db.write() as session:
        existing = session.get(Experiment, exp_id)
        stored = {j.id: j for j in session.scalars(select(Job).where(Job.experiment_id == exp_id))} if existing else {}
        for job_id, job in stored.items():
            theirs = jobs_by_id.get(job_id)
            if theirs is not None and job.run_key and theirs.get("run_key") and job.run_key != theirs["run_key"]:
                raise ExportError(f"job {job_id} exists in this store with another run key: a different experiment")
        e = exp_data.experiment
        if existing is None:
            session.add(
                Experiment(
                    id=exp_id, name=e["name"], spec=e["spec"], spec_hash=e["spec_hash"], idempotency_key=None,
                    priority=e.get("priority") or "normal", job_count=len(exp_data.jobs), event_seq=0,
                    created_at=parse_time(e.get("created_at")) or utcnow(),
                )
            )
            session.flush()
            append_event(session, exp_id, "experiment.created", {"name": e["name"], "job_count": len(exp_data.jobs), "imported": True})
            result.created = True
        elif existing.spec_hash != e["spec_hash"] and set(stored) <= set(jobs_by_id):
            # a later export of the same study (e.g. topped up with more seeds): its spec wins
            existing.spec, existing.spec_hash, existing.name = e["spec"], e["spec_hash"], e["name"]
            existing.job_count = len(set(stored) | set(jobs_by_id))
            result.notes.append("the experiment's spec was updated to the export's")
        elif existing.spec_hash != e["spec_hash"]:
            result.notes.append("the store holds jobs the export lacks: the store's spec was kept")
        followers = _records_to_follow(session, exp_data, stored)  # before the job states change
        _import_jobs(session, exp_id, exp_data, stored, result)
        _import_superseded(session, exp_data, jobs_by_id, result)  # first: what it holds is never archived twice
        _follow_export(session, exp_id, exp_data, followers, result)
        _import_rows(session, exp_id, exp_data, jobs_by_id, fresh=existing is None, result=result)
        for job_id in result.records_mended:
            recount_episodes(session, job_id)
    if artifacts is not None:
        for rel in sorted(exp_data.manifest.get("files", {})):
            parts = rel.split("/")
            if len(parts) != 3 or parts[0] != "checkpoints" or parts[1] not in jobs_by_id or not CHECKPOINT_NAME.match(parts[2]):
                continue
            target = ("jobs", parts[1], "checkpoints", parts[2])
            if not artifacts.exists(target):
                blob = (root / rel).read_bytes()
                try:  # what a worker would read: checksum, then tensors and plain data only (never unpickled code)
                    decode_state(blob, parts[2], map_location="cpu")
                except CorruptCheckpoint as exc:
                    result.checkpoints_refused.append(rel)
                    result.notes.append(f"{rel} not imported: {exc}; the job starts over from its stored episodes")
                    continue
                artifacts.put_bytes(target, blob)
                result.checkpoints_added += 1
    elif any(rel.startswith("checkpoints/") for rel in exp_data.manifest.get("files", {})):
        result.notes.append("checkpoints not imported: no artifact store given")
    return result


def _import_jobs(session: Session, exp_id: str, exp_data: Export, stored: dict[str, Job], result: ImportResult) -> None:
    new_rows = [_job_row(exp_id, j) for j in exp_data.jobs if j["id"] not in stored]
    for start in range(0, len(new_rows), CHUNK):
        session.execute(insert(Job), new_rows[start : start + CHUNK])
    result.jobs_added = len(new_rows)
    events = [(r["id"], "job.status", {"status": r["status"], "attempt": r["attempt"], "reason": "imported"}) for r in new_rows]
    for j in exp_data.jobs:
        mine = stored.get(j["id"])
        if mine is None or mine.status == "finished" or j["status"] != "finished":
            continue
        # this store stopped short of what the export finished: take the finished state
        row = _job_row(exp_id, j)
        values = {k: row[k] for k in ("status", "attempt", "episodes_done", "episodes_total", "current_phase",
                                       "current_episode", "error", "traceback", "summary", "started_at", "finished_at", "updated_at")}
        session.execute(update(Job).where(Job.id == j["id"], Job.status != "finished").values(**values, lost_count=0))
        result.jobs_updated += 1
        events.append((j["id"], "job.status", {"status": "finished", "attempt": row["attempt"], "reason": "imported"}))
    append_events(session, exp_id, events)


def _value(text: str) -> float | None:
    return None if text == "" else float(text)


def _import_rows(
    session: Session, exp_id: str, exp_data: Export, jobs_by_id: dict[str, dict[str, Any]], fresh: bool, result: ImportResult
) -> None:
    """Metric and episode rows, first-write-wins; new rows of a known experiment are announced as events."""
    new_records: dict[str, dict[tuple[str, int, str], dict[str, float | None]]] = defaultdict(dict)
    batch: list[dict[str, Any]] = []
    values: dict[tuple[str, str, int, str, str], float | None] = {}

    def flush() -> None:
        added = _insert_ignore(session, Metric.__table__, batch, ["job_id", "phase", "episode", "cell", "name"])
        result.metric_rows_added += len(added)
        if not fresh:
            for key in added:
                job_id, phase, episode, cell, name = key
                rec = new_records[job_id].setdefault((phase, int(episode), cell), {})
                rec[name] = values[(job_id, phase, int(episode), cell, name)]
        batch.clear()
        values.clear()

    for row in csv_rows(exp_data.root / "metrics.csv", exports.COLUMNS):
        job = jobs_by_id.get(row["job_id"])
        if job is None or (row["env"], row["method"], int(row["seed"])) != (job["env"], job["method"], int(job["seed"])):
            raise ExportError(f"metrics.csv: row for unknown job or wrong (env, method, seed): {row}")
        if row["phase"] not in PHASES:
            raise ExportError(f"metrics.csv: unknown phase {row['phase']!r}")
        item = {"job_id": row["job_id"], "phase": row["phase"], "episode": int(row["episode"]), "cell": row["cell"],
                "name": row["name"], "value": _value(row["value"])}
        batch.append(item)
        values[(item["job_id"], item["phase"], item["episode"], item["cell"], item["name"])] = item["value"]
        if len(batch) >= CHUNK:
            flush()
    flush()
    episodes: list[dict[str, Any]] = []
    for row in csv_rows(exp_data.root / "episodes.csv", EPISODE_COLUMNS):
        if row["job_id"] not in jobs_by_id or row["phase"] not in PHASES:
            raise ExportError(f"episodes.csv: row for an unknown job or phase: {row}")
        episodes.append({"job_id": row["job_id"], "phase": row["phase"], "episode": int(row["episode"]),
                         "cell": row["cell"], "params": json.loads(row["params"] or "{}")})
        if len(episodes) >= CHUNK:
            result.episode_rows_added += len(_insert_ignore(session, Episode.__table__, episodes, ["job_id", "phase", "episode", "cell"]))
            episodes.clear()
    result.episode_rows_added += len(_insert_ignore(session, Episode.__table__, episodes, ["job_id", "phase", "episode", "cell"]))
    # a running API keeps metric columns in memory and follows the event log: tell it
    for job_id, recs in new_records.items():
        items = sorted(recs.items())
        for start in range(0, len(items), 200):
            records = [{"phase": p, "episode": e, "cell": c or None, "metrics": m} for (p, e, c), m in items[start : start + 200]]
            append_event(session, exp_id, "metrics", {"records": records, "new_rows": sum(len(r["metrics"]) for r in records), "imported": True}, job_id=job_id)


def _archive_row(row: dict[str, str], jobs_by_id: dict[str, dict[str, Any]], name: str) -> dict[str, Any]:
    """One archive row of the export as the store keeps it; ExportError for a row of no job of the export."""
    if row["job_id"] not in jobs_by_id or row["phase"] not in PHASES:
        raise ExportError(f"{name}: row for an unknown job or phase: {row}")
    if not re.fullmatch(r"[0-9a-f]{1,32}", row["mend_id"] or ""):
        raise ExportError(f"{name}: mend_id {row['mend_id'][:40]!r} is not a mend id")
    superseded_at = parse_time(row["superseded_at"])
    if superseded_at is None:
        raise ExportError(f"{name}: a row without superseded_at: {row}")
    return {
        "job_id": row["job_id"], "mend_id": row["mend_id"], "superseded_at": superseded_at,
        "superseded_by": int(row["superseded_by"]) if row["superseded_by"] else None,
        "attempt": int(row["attempt"]) if row["attempt"] else None,
        "phase": row["phase"], "episode": int(row["episode"]), "cell": row["cell"],
    }


def _import_superseded(session: Session, exp_data: Export, jobs_by_id: dict[str, dict[str, Any]], result: ImportResult) -> None:
    """The export's archive of mended records, if it has one (older exports do not), first-write-wins on the mend's keys.

    Each job that gets archive rows has ``superseded_rows`` recounted from its archive.
    """
    files = exp_data.manifest.get("files", {})
    touched: set[str] = set()
    for name, model, columns, extra in (
        (SUPERSEDED_METRICS, SupersededMetric, SUPERSEDED_METRIC_COLUMNS, ("name",)),
        (SUPERSEDED_EPISODES, SupersededEpisode, SUPERSEDED_EPISODE_COLUMNS, ()),
    ):
        if name not in files:
            continue
        keys = ["job_id", "mend_id", "phase", "episode", "cell", *extra]
        batch: list[dict[str, Any]] = []
        for row in csv_rows(exp_data.root / name, columns):
            item = _archive_row(row, jobs_by_id, name)
            if model is SupersededMetric:
                item.update(name=row["name"], value=_value(row["value"]))
            else:
                item.update(params=json.loads(row["params"] or "{}"), created_at=parse_time(row["created_at"]))
            batch.append(item)
            if len(batch) >= CHUNK:
                result.superseded_rows_added += len(_insert_ignore(session, model.__table__, batch, keys))
                touched.update(r["job_id"] for r in batch)
                batch.clear()
        result.superseded_rows_added += len(_insert_ignore(session, model.__table__, batch, keys))
        touched.update(r["job_id"] for r in batch)
    for job_id in sorted(touched):
        recount_superseded(session, job_id)


def _export_mends(exp_data: Export) -> dict[str, set[str]]:
    """Per job, the mend ids in the export's archive (none for an export without one)."""
    out: dict[str, set[str]] = defaultdict(set)
    if SUPERSEDED_METRICS in exp_data.manifest.get("files", {}):
        for row in csv_rows(exp_data.root / SUPERSEDED_METRICS, SUPERSEDED_METRIC_COLUMNS):
            out[row["job_id"]].add(row["mend_id"])
    return out


def _records_to_follow(session: Session, exp_data: Export, stored: dict[str, Job]) -> set[str]:
    """The existing jobs whose record the store takes from the export instead of keeping its own rows first.

    Two cases: the export finished a job the store has not (the job takes the export's
    finished state, so its rows must be the ones that summary was computed from); and
    the export's archive holds a mend of the job this store has not seen (the source
    replaced rows this store still holds), unless the job runs here now: its execution
    writes its own trajectory.  Every other job keeps first-write-wins.
    """
    finished = {j["id"] for j in exp_data.jobs if j["status"] == "finished"}
    follow = {jid for jid, job in stored.items() if job.status != "finished" and jid in finished}
    mends = {jid: ids for jid, ids in _export_mends(exp_data).items() if jid in stored and stored[jid].status != "running"}
    if mends:
        seen = set(session.execute(
            select(SupersededMetric.job_id, SupersededMetric.mend_id).where(SupersededMetric.job_id.in_(sorted(mends))).distinct()
        ).all())
        follow |= {jid for jid, ids in mends.items() if any((jid, m) not in seen for m in ids)}
    return follow


def _export_metric_rows(exp_data: Export, job_ids: set[str]) -> dict[str, list[dict[str, Any]]]:
    """The export's metric rows of ``job_ids`` as ``records.write_records`` builds them (one pass over the file)."""
    out: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in csv_rows(exp_data.root / "metrics.csv", exports.COLUMNS):
        if row["job_id"] in job_ids and row["phase"] in PHASES:
            out[row["job_id"]].append({"phase": row["phase"], "episode": int(row["episode"]), "cell": row["cell"],
                                       "name": row["name"], "value": _value(row["value"])})
    return out


def _archived(session: Session, job_id: str) -> Kept:
    """What the job's archive holds already (metric values, and episode keys), so a mend never copies it twice."""
    metrics = session.execute(select(SupersededMetric.phase, SupersededMetric.episode, SupersededMetric.cell,
                                     SupersededMetric.name, SupersededMetric.value).where(SupersededMetric.job_id == job_id))
    episodes = session.execute(select(SupersededEpisode.phase, SupersededEpisode.episode, SupersededEpisode.cell)
                               .where(SupersededEpisode.job_id == job_id))
    return frozenset([(p, int(e), c or "", n, v) for p, e, c, n, v in metrics]
                     + [(p, int(e), c or "", None, None) for p, e, c in episodes])


def _follow_export(session: Session, exp_id: str, exp_data: Export, followers: set[str], result: ImportResult) -> None:
    """Mends each follower's record to the export's, as a diverged replay would (``service.core.mending``).

    The store's rows from the first value that differs from the export's on move to the
    archive (those the imported archive holds already are not copied again), a
    ``job.record_diverged`` event with reason ``imported`` says so, and the export's rows
    then go in as new rows.
    """
    if not followers:
        return
    rows = _export_metric_rows(exp_data, followers)
    attempts = {j["id"]: int(j.get("attempt") or 1) for j in exp_data.jobs}
    for job_id in sorted(followers):
        mend = mend_if_diverged(session, exp_id, job_id, rows.get(job_id, []), attempts[job_id],
                                kept=_archived(session, job_id), reason="imported")
        if mend is not None:
            d = mend.divergence
            result.records_mended.append(job_id)
            result.notes.append(f"job {job_id}: this store's rows differed from the export's from {d.phase} {d.episode} on; "
                                f"the export's record was taken and {mend.metric_rows} of this store's metric rows moved to the archive")
