"""``casrl export``: an experiment of the store written out as an export folder (see the package's docstring)."""

from __future__ import annotations

import csv
import io
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import yaml
from sqlalchemy import func, select

from casrl.checkpoint import CorruptCheckpoint, unseal
from service.core.artifacts import ArtifactStore
from service.core.checkpoints import checkpoint_file
from service.core.contract import run_key
from service.core.db import Database
from service.core.models import Episode, Experiment, Job, SupersededEpisode, SupersededMetric
from service.core.types import utcnow
from service.results import exports
from service.results.transfer.layout import (
    EPISODE_COLUMNS, FORMAT, JOB_FIELDS, MANIFEST, SUPERSEDED_EPISODE_COLUMNS, SUPERSEDED_EPISODES,
    SUPERSEDED_METRIC_COLUMNS, SUPERSEDED_METRICS, TIMES, atomic_write, iso, stream_to,
)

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
    for f in TIMES:
        entry[f] = iso(entry[f])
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


def _csv_chunks(header: tuple[str, ...], batches: Iterator[list[tuple[Any, ...]]]) -> Iterator[bytes]:
    """CSV with ``header``, one encoded chunk per batch of rows (floats as ``repr``: exact on the way back)."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(header)
    for rows in batches:
        writer.writerows(rows)
        yield buf.getvalue().encode()
        buf.seek(0)
        buf.truncate()
    if buf.tell():
        yield buf.getvalue().encode()


def _superseded_batches(db: Database, model: Any, columns: tuple[str, ...], job_ids: list[str]) -> Iterator[list[tuple[Any, ...]]]:
    """The archive rows of ``model`` job by job, mend by mend (oldest first), in key order; times as ISO text."""
    keys = [c for c in ("phase", "episode", "cell", "name") if c in columns]
    with db.read() as session:
        for job_id in job_ids:
            stmt = (
                select(*(getattr(model, c) for c in columns))
                .where(model.job_id == job_id)
                .order_by(model.superseded_at, model.mend_id, *(getattr(model, c) for c in keys))
            )
            rows = []
            for row in session.execute(stmt):
                item = dict(zip(columns, row))
                item["superseded_at"], item["cell"] = iso(item["superseded_at"]), item["cell"] or ""
                if "params" in item:
                    item["params"] = json.dumps(item["params"] or {}, sort_keys=True)
                    item["created_at"] = iso(item["created_at"])
                rows.append(tuple(item[c] for c in columns))
            yield rows


def _archived_rows(db: Database, experiment_id: str) -> int:
    """How many archive rows (metrics and episodes) the experiment's jobs have: an export writes the archive files only then."""
    with db.read() as session:
        return sum(
            int(session.scalar(select(func.count()).select_from(model).join(Job, Job.id == model.job_id)
                               .where(Job.experiment_id == experiment_id)) or 0)
            for model in (SupersededMetric, SupersededEpisode)
        )


def _export_superseded(db: Database, out: Path, experiment_id: str, job_ids: list[str], files: dict[str, dict[str, Any]]) -> bool:
    """The archive files when the experiment has mended records (files replaced), none otherwise; returns which."""
    targets = ((SUPERSEDED_METRICS, SupersededMetric, SUPERSEDED_METRIC_COLUMNS),
               (SUPERSEDED_EPISODES, SupersededEpisode, SUPERSEDED_EPISODE_COLUMNS))
    if not _archived_rows(db, experiment_id):
        for name, _model, _cols in targets:
            (out / name).unlink(missing_ok=True)  # from an earlier export of this folder (a job since removed)
        return False
    for name, model, cols in targets:
        sha, rows = stream_to(out / name, _csv_chunks(cols, _superseded_batches(db, model, cols, job_ids)))
        files[name] = {"sha256": sha, "rows": rows}
    return True


def _checkpoint_store(job: Job, artifacts: ArtifactStore) -> Any:
    from service.core.checkpoints import FsspecCheckpointStore

    return FsspecCheckpointStore(artifacts, job.id)


def _newest_intact(store: Any) -> tuple[int, bytes] | None:
    """The newest checkpoint whose checksum verifies: a torn one is not shipped to another machine."""
    for episode, blob in store.newest_first():
        try:
            unseal(blob, checkpoint_file(episode))
        except CorruptCheckpoint:
            continue
        return episode, blob
    return None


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
            "created_at": iso(exp.created_at),
        }
    files: dict[str, dict[str, Any]] = {}
    spec_text = yaml.safe_dump(_in_field_order(experiment["spec"]), sort_keys=False)
    files["spec.yaml"] = {"sha256": atomic_write(out / "spec.yaml", spec_text.encode())}
    files["jobs.json"] = {"sha256": atomic_write(out / "jobs.json", (json.dumps(entries, indent=1, sort_keys=True) + "\n").encode())}
    # metrics after the job states: a job's rows are at least what its state says
    sha, rows = stream_to(out / "metrics.csv", exports.csv_stream(db, experiment_id))
    files["metrics.csv"] = {"sha256": sha, "rows": rows}
    sha, rows = stream_to(out / "episodes.csv", _episode_chunks(db, [j.id for j in jobs]))
    files["episodes.csv"] = {"sha256": sha, "rows": rows}
    mended = _export_superseded(db, out, experiment_id, [j.id for j in jobs], files)
    saved: list[str] = []
    ckpt_root = out / "checkpoints"
    if checkpoints:
        assert artifacts is not None
        keep: set[Path] = set()
        for job in jobs:
            if job.status == "finished":
                continue  # a finished job never resumes
            latest = _newest_intact(_checkpoint_store(job, artifacts))
            if latest is None:
                continue
            rel = f"checkpoints/{job.id}/{checkpoint_file(latest[0])}"
            (out / rel).parent.mkdir(parents=True, exist_ok=True)
            files[rel] = {"sha256": atomic_write(out / rel, latest[1])}
            keep.add(out / rel)
            saved.append(rel)
        for stale in sorted(ckpt_root.rglob("*.pt")) if ckpt_root.exists() else []:
            if stale not in keep:  # from an earlier export of this folder
                stale.unlink()
    elif ckpt_root.exists():
        shutil.rmtree(ckpt_root)
    counts = {
        "jobs": len(entries),
        "by_status": {s: sum(e["status"] == s for e in entries) for s in sorted({e["status"] for e in entries})},
        "metric_rows": files["metrics.csv"]["rows"],
        "episode_rows": files["episodes.csv"]["rows"],
        "checkpoints": len(saved),
    }
    if mended:
        counts["superseded_metric_rows"] = files[SUPERSEDED_METRICS]["rows"]
        counts["superseded_episode_rows"] = files[SUPERSEDED_EPISODES]["rows"]
    manifest = {
        "format": FORMAT,
        # 1 reads as before; 2 only for an export with an archive, which a reader of 1 would refuse anyway
        "version": 2 if mended else 1,
        "exported_at": utcnow().isoformat(),
        "experiment": experiment,
        "counts": counts,
        "files": files,
    }
    atomic_write(out / MANIFEST, (json.dumps(manifest, indent=1, sort_keys=True) + "\n").encode())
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
