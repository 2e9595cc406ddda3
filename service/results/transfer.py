"""An experiment as a folder, and back: ``casrl export`` / ``casrl import``.

A study runs for hours on several machines and must outlive any one store.  An export
holds everything the figures and the claims table are computed from, in plain files
that diff well in git:

    experiment.json   the manifest: format, version, the experiment row, counts, and the
                      SHA-256 of every other file (written last: a folder without it is
                      an export that did not finish)
    spec.yaml         the experiment spec, ready for ``casrl submit``
    jobs.json         every job: id, env, method, seed, run key, RunSpec, resolved
                      configuration, status, attempts, error, summary, times
    metrics.csv       every metric row, in the service's export format (service.results.exports)
    episodes.csv      every episode's context parameters (job_id, phase, episode, cell, params)
    checkpoints/      optional (--checkpoints): the newest checkpoint of every unfinished
                      job, so another machine resumes it instead of starting over

An import loads that folder into any store (SQLite or PostgreSQL) in one transaction,
idempotently: experiment and job rows keep their ids (job ids are digests of the
experiment id, env, method and seed), metric and episode rows are inserted with
``ON CONFLICT DO NOTHING`` on their unique keys, so importing twice changes nothing and
importing a later export of the same experiment adds only what is new.  A job that was
queued or running when it was exported has no execution in the new store: it is
imported as cancelled, and submitting the spec again (or ``POST /jobs/{id}/retry``)
resumes it from its checkpoint.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import shutil
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import yaml
from sqlalchemy import Table, insert, select, update
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.core import jobs as transitions
from service.core.artifacts import ArtifactStore, safe_component
from service.core.checkpoints import CHECKPOINT_NAME, checkpoint_file
from service.core.contract import run_key
from service.core.db import Database
from service.core.events import append_event, append_events
from service.core.models import Episode, Experiment, Job, Metric
from service.core.types import utcnow
from service.results import exports

FORMAT = "casrl-experiment-export"
VERSION = 1
MANIFEST = "experiment.json"
EPISODE_COLUMNS = ("job_id", "phase", "episode", "cell", "params")
_CHUNK = 1000
#: the job columns an export carries (the rest are execution details of the source store)
JOB_FIELDS = (
    "id", "env", "method", "seed", "run_key", "run_spec", "status", "attempt", "lost_count", "max_attempts",
    "episodes_done", "episodes_total", "current_phase", "current_episode", "queue", "timeout_s",
    "error", "traceback", "summary", "created_at", "started_at", "finished_at",
)
_TIMES = ("created_at", "started_at", "finished_at")


class ExportError(ValueError):
    """A folder that is not a complete, unaltered export, or one that clashes with the store."""


# ----------------------------------------------------------------------------- files
def _atomic_write(path: Path, data: bytes) -> str:
    """Write via a temporary name and a rename; returns the SHA-256 of ``data``."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)
    return hashlib.sha256(data).hexdigest()


def _stream_to(path: Path, chunks: Iterator[bytes]) -> tuple[str, int]:
    """Stream ``chunks`` into ``path`` atomically; returns (SHA-256, data lines after the header)."""
    tmp = path.with_name(f".{path.name}.tmp")
    digest, lines = hashlib.sha256(), 0
    with tmp.open("wb") as fh:
        for chunk in chunks:
            fh.write(chunk)
            digest.update(chunk)
            lines += chunk.count(b"\n")
    os.replace(tmp, path)
    return digest.hexdigest(), max(0, lines - 1)


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def _parse_time(value: str | None) -> datetime | None:
    return None if not value else datetime.fromisoformat(value)


# ----------------------------------------------------------------------------- export
def _resolved(job: Job) -> tuple[dict[str, Any] | None, str | None, str | None]:
    """(resolved config, run key as this library computes it, error) for a job's RunSpec."""
    from casrl.run import resolve_config
    from casrl.spec import RunSpec

    try:
        return resolve_config(RunSpec.model_validate(job.run_spec)).model_dump(mode="json"), run_key(job.run_spec), None
    except Exception as exc:  # noqa: BLE001 - a RunSpec this library no longer accepts is still exported
        return None, None, f"{type(exc).__name__}: {exc}"


def _job_entry(job: Job) -> dict[str, Any]:
    entry = {f: getattr(job, f) for f in JOB_FIELDS}
    for f in _TIMES:
        entry[f] = _iso(entry[f])
    config, key_now, error = _resolved(job)
    if entry["run_key"] is None:  # a job stored before run keys existed
        entry["run_key"] = key_now
    entry["config"] = job.config if job.config is not None else config
    # False: the library that exported no longer resolves this RunSpec to the configuration
    # the job was planned with, so ``config`` shows today's meaning of the RunSpec
    entry["config_matches_run_key"] = key_now is not None and key_now == entry["run_key"]
    if error:
        entry["config_error"] = error
    return entry


def _episode_chunks(db: Database, job_ids: list[str]) -> Iterator[bytes]:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(EPISODE_COLUMNS)
    with db.read() as session:
        for job_id in job_ids:
            rows = session.execute(
                select(Episode.phase, Episode.episode, Episode.cell, Episode.params)
                .where(Episode.job_id == job_id)
                .order_by(Episode.phase, Episode.episode, Episode.cell)
            )
            for phase, episode, cell, params in rows:
                writer.writerow((job_id, phase, int(episode), cell or "", json.dumps(params or {}, sort_keys=True)))
            yield buf.getvalue().encode()
            buf.seek(0)
            buf.truncate()
    if buf.tell():
        yield buf.getvalue().encode()


def _checkpoint_store(job: Job, artifacts: ArtifactStore) -> Any:
    from service.core.checkpoints import FsspecCheckpointStore

    return FsspecCheckpointStore(artifacts, job.id)


def export_experiment(
    db: Database,
    experiment_id: str,
    out: Path,
    artifacts: ArtifactStore | None = None,
    checkpoints: bool = False,
) -> dict[str, Any]:
    """Write the export of ``experiment_id`` into ``out`` (created; files replaced); returns the manifest."""
    if checkpoints and artifacts is None:
        raise ValueError("exporting checkpoints needs the artifact store")
    out.mkdir(parents=True, exist_ok=True)
    with db.read() as session:
        exp = session.get(Experiment, experiment_id)
        if exp is None:
            raise KeyError(experiment_id)
        jobs = list(session.scalars(select(Job).where(Job.experiment_id == experiment_id).order_by(Job.env, Job.method, Job.seed)))
        entries = [_job_entry(j) for j in jobs]
        experiment = {
            "id": exp.id,
            "name": exp.name,
            "spec": exp.spec,
            "spec_hash": exp.spec_hash,
            "priority": exp.priority,
            "job_count": exp.job_count,
            "created_at": _iso(exp.created_at),
        }
    files: dict[str, dict[str, Any]] = {}
    spec_text = yaml.safe_dump(_in_field_order(experiment["spec"]), sort_keys=False)
    files["spec.yaml"] = {"sha256": _atomic_write(out / "spec.yaml", spec_text.encode())}
    files["jobs.json"] = {"sha256": _atomic_write(out / "jobs.json", (json.dumps(entries, indent=1, sort_keys=True) + "\n").encode())}
    # metrics after the job states: a job's rows are at least what its state says
    sha, rows = _stream_to(out / "metrics.csv", exports.csv_stream(db, experiment_id))
    files["metrics.csv"] = {"sha256": sha, "rows": rows}
    sha, rows = _stream_to(out / "episodes.csv", _episode_chunks(db, [j.id for j in jobs]))
    files["episodes.csv"] = {"sha256": sha, "rows": rows}
    saved: list[str] = []
    ckpt_root = out / "checkpoints"
    if checkpoints:
        assert artifacts is not None
        keep: set[Path] = set()
        for job in jobs:
            if job.status == "finished":
                continue  # a finished job never resumes
            latest = _checkpoint_store(job, artifacts).latest()
            if latest is None:
                continue
            rel = f"checkpoints/{job.id}/{checkpoint_file(latest[0])}"
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            files[rel] = {"sha256": _atomic_write(out / rel, latest[1])}
            keep.add(out / rel)
            saved.append(rel)
        for stale in sorted(ckpt_root.rglob("*.pt")) if ckpt_root.exists() else []:
            if stale not in keep:  # from an earlier export of this folder
                stale.unlink()
    elif ckpt_root.exists():
        shutil.rmtree(ckpt_root)
    manifest = {
        "format": FORMAT,
        "version": VERSION,
        "exported_at": utcnow().isoformat(),
        "experiment": experiment,
        "counts": {
            "jobs": len(entries),
            "by_status": {s: sum(e["status"] == s for e in entries) for s in sorted({e["status"] for e in entries})},
            "metric_rows": files["metrics.csv"]["rows"],
            "episode_rows": files["episodes.csv"]["rows"],
            "checkpoints": len(saved),
        },
        "files": files,
    }
    _atomic_write(out / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
    return manifest


def _in_field_order(spec: dict[str, Any]) -> dict[str, Any]:
    """The spec with its keys in the spec model's order, so ``spec.yaml`` reads like a spec a person
    writes and comes out the same whichever store it passed through (PostgreSQL's JSONB and the
    manifest's sorted keys both lose the submitted order).  A spec the model would change (one
    stored by another version) is written as stored: the file must hash to the stored spec."""
    from service.experiments.spec import ExperimentSpec

    try:
        ordered = ExperimentSpec.model_validate(spec).model_dump(mode="json")
    except ValueError:
        return spec
    return ordered if ordered == spec else spec


# ----------------------------------------------------------------------------- reading an export
@dataclass
class Export:
    root: Path
    manifest: dict[str, Any]
    jobs: list[dict[str, Any]]

    @property
    def experiment(self) -> dict[str, Any]:
        return self.manifest["experiment"]

    @property
    def experiment_id(self) -> str:
        return str(self.experiment["id"])


def read_manifest(root: Path) -> dict[str, Any]:
    path = root / MANIFEST
    if not path.is_file():
        raise ExportError(f"{root}: no {MANIFEST}; not an export, or one that did not finish")
    manifest = json.loads(path.read_text())
    if manifest.get("format") != FORMAT:
        raise ExportError(f"{path}: format {manifest.get('format')!r} is not {FORMAT!r}")
    if int(manifest.get("version", 0)) > VERSION:
        raise ExportError(f"{path}: version {manifest.get('version')} is newer than this service reads ({VERSION})")
    return manifest


def open_export(root: Path) -> Export:
    """Read and verify an export: every file listed in the manifest, by SHA-256."""
    root = Path(root)
    manifest = read_manifest(root)
    for rel, meta in sorted(manifest.get("files", {}).items()):
        path = root / rel
        if not path.is_file():
            raise ExportError(f"{root}: {rel} is missing")
        if _sha256(path) != meta["sha256"]:
            raise ExportError(f"{root}: {rel} does not match its SHA-256 in {MANIFEST} (edited or truncated)")
    jobs = json.loads((root / "jobs.json").read_text())
    exp_id = str(manifest["experiment"]["id"])
    safe_component(exp_id)
    for j in jobs:
        safe_component(j["id"])
        if j["id"] != transitions.job_id_for(exp_id, j["env"], j["method"], int(j["seed"])):
            raise ExportError(f"{root}: job {j['id']} is not the id of {exp_id}/{j['env']}/{j['method']}/{j['seed']}")
    return Export(root, manifest, jobs)


def _csv_rows(path: Path, columns: tuple[str, ...]) -> Iterator[dict[str, str]]:
    with path.open(newline="") as fh:
        reader = csv.DictReader(fh)
        if tuple(reader.fieldnames or ()) != columns:
            raise ExportError(f"{path}: columns {reader.fieldnames} are not {list(columns)}")
        yield from reader


# ----------------------------------------------------------------------------- import
@dataclass
class ImportResult:
    experiment_id: str
    created: bool = False
    jobs_added: int = 0
    jobs_updated: int = 0
    metric_rows_added: int = 0
    episode_rows_added: int = 0
    checkpoints_added: int = 0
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
        "created_at": _parse_time(j.get("created_at")) or now,
        "started_at": _parse_time(j.get("started_at")),
        "finished_at": _parse_time(j.get("finished_at")) or (now if status != j["status"] else None),
        "updated_at": now,
    }


def import_export(db: Database, root: Path, artifacts: ArtifactStore | None = None) -> ImportResult:
    """Load the export in ``root`` into ``db`` (one transaction); checkpoints into ``artifacts``."""
    exp_data = open_export(root)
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
                    created_at=_parse_time(e.get("created_at")) or utcnow(),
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
        _import_jobs(session, exp_id, exp_data, stored, result)
        _import_rows(session, exp_id, exp_data, jobs_by_id, fresh=existing is None, result=result)
    if artifacts is not None:
        for rel in sorted(exp_data.manifest.get("files", {})):
            parts = rel.split("/")
            if len(parts) != 3 or parts[0] != "checkpoints" or parts[1] not in jobs_by_id or not CHECKPOINT_NAME.match(parts[2]):
                continue
            target = ("jobs", parts[1], "checkpoints", parts[2])
            if not artifacts.exists(target):
                artifacts.put_bytes(target, (root / rel).read_bytes())
                result.checkpoints_added += 1
    elif any(rel.startswith("checkpoints/") for rel in exp_data.manifest.get("files", {})):
        result.notes.append("checkpoints not imported: no artifact store given")
    return result


def _import_jobs(session: Session, exp_id: str, exp_data: Export, stored: dict[str, Job], result: ImportResult) -> None:
    new_rows = [_job_row(exp_id, j) for j in exp_data.jobs if j["id"] not in stored]
    for start in range(0, len(new_rows), _CHUNK):
        session.execute(insert(Job), new_rows[start : start + _CHUNK])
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

    for row in _csv_rows(exp_data.root / "metrics.csv", exports.COLUMNS):
        job = jobs_by_id.get(row["job_id"])
        if job is None or (row["env"], row["method"], int(row["seed"])) != (job["env"], job["method"], int(job["seed"])):
            raise ExportError(f"metrics.csv: row for unknown job or wrong (env, method, seed): {row}")
        if row["phase"] not in PHASES:
            raise ExportError(f"metrics.csv: unknown phase {row['phase']!r}")
        item = {"job_id": row["job_id"], "phase": row["phase"], "episode": int(row["episode"]), "cell": row["cell"],
                "name": row["name"], "value": _value(row["value"])}
        batch.append(item)
        values[(item["job_id"], item["phase"], item["episode"], item["cell"], item["name"])] = item["value"]
        if len(batch) >= _CHUNK:
            flush()
    flush()
    episodes: list[dict[str, Any]] = []
    for row in _csv_rows(exp_data.root / "episodes.csv", EPISODE_COLUMNS):
        if row["job_id"] not in jobs_by_id or row["phase"] not in PHASES:
            raise ExportError(f"episodes.csv: row for an unknown job or phase: {row}")
        episodes.append({"job_id": row["job_id"], "phase": row["phase"], "episode": int(row["episode"]),
                         "cell": row["cell"], "params": json.loads(row["params"] or "{}")})
        if len(episodes) >= _CHUNK:
            result.episode_rows_added += len(_insert_ignore(session, Episode.__table__, episodes, ["job_id", "phase", "episode", "cell"]))
            episodes.clear()
    result.episode_rows_added += len(_insert_ignore(session, Episode.__table__, episodes, ["job_id", "phase", "episode", "cell"]))
    # a running API keeps metric columns in memory and follows the event log: tell it
    for job_id, recs in new_records.items():
        items = sorted(recs.items())
        for start in range(0, len(items), 200):
            records = [{"phase": p, "episode": e, "cell": c or None, "metrics": m} for (p, e, c), m in items[start : start + 200]]
            append_event(session, exp_id, "metrics", {"records": records, "new_rows": sum(len(r["metrics"]) for r in records), "imported": True}, job_id=job_id)


__all__ = ["Export", "ExportError", "ImportResult", "export_experiment", "import_export", "open_export", "read_manifest"]


# ----------------------------------------------------------------------------- as one archive (HTTP)
#: the largest export POST /experiments/import accepts
MAX_ARCHIVE_BYTES = 2 << 30


def pack(root: Path, target: Path) -> None:
    """An export folder as a gzipped tar (``target``), paths relative to the folder."""
    import tarfile

    with tarfile.open(target, "w:gz") as tar:
        for path in sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")):
            tar.add(path, arcname=path.relative_to(root).as_posix(), recursive=False)


def unpack(archive: Path, target: Path) -> None:
    """Extract an uploaded export; only plain files and folders under ``target`` (the 'data' filter)."""
    import tarfile

    with tarfile.open(archive, "r:gz") as tar:
        try:
            tar.extractall(target, filter="data")
        except tarfile.FilterError as exc:
            raise ExportError(f"archive refused: {exc}") from exc
    entries = [p for p in target.iterdir()]
    if len(entries) == 1 and entries[0].is_dir() and not (target / MANIFEST).exists():
        for p in entries[0].iterdir():  # a folder packed with its own name on top
            p.rename(target / p.name)
