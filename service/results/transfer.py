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
    superseded_metrics.csv, superseded_episodes.csv
                      only when a diverged replay mended a job's record
                      (service.core.mending): the rows it moved to the archive, with
                      the mend, the attempt that wrote them and the one that replaced
                      them.  Their presence says the record was mended (manifest
                      version 2); an export without them is version 1, as before

An import loads that folder into any store (SQLite or PostgreSQL) in one transaction,
idempotently: experiment and job rows keep their ids (job ids are digests of the
experiment id, env, method and seed), metric and episode rows are inserted with
``ON CONFLICT DO NOTHING`` on their unique keys, so importing twice changes nothing and
importing a later export of the same experiment adds only what is new.  A job that was
queued or running when it was exported has no execution in the new store: it is
imported as cancelled, and submitting the spec again (or ``POST /jobs/{id}/retry``)
resumes it from its checkpoint.

An export is input from elsewhere, so an import trusts nothing in it:

* an uploaded archive is unpacked under caps on its total size and member count
  (``CASRL_IMPORT_MAX_BYTES``, ``CASRL_IMPORT_MAX_MEMBERS``), counted while it streams,
  plain files and folders only; past a cap it stops and removes what it wrote;
* the manifest may list only the files an export holds, as paths inside its folder (no
  ``..``, no absolute path, no link), and no message says whether a path outside exists;
* the experiment's spec and every job's RunSpec and configuration pass the very checks
  ``POST /experiments`` applies (``ExperimentSpec``, ``check_configs``), a 422 naming the
  field otherwise;
* a checkpoint is imported only if the library reads it (``casrl.checkpoint.decode_state``:
  its checksum, and tensors and plain data only, never unpickled code); one it refuses is
  left out, named in the result's notes.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import os
import re
import shutil
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from zlib import error as zlib_error

import yaml
from sqlalchemy import Table, func, insert, select, update
from sqlalchemy.orm import Session

from casrl.checkpoint import CorruptCheckpoint, decode_state, unseal
from casrl.run import PHASES
from service.core import jobs as transitions
from service.core.artifacts import ArtifactStore, safe_component
from service.core.checkpoints import CHECKPOINT_NAME, checkpoint_file
from service.core.contract import resolved_config, run_key
from service.core.db import Database
from service.core.events import append_event, append_events
from service.core.mending import Kept, mend_if_diverged, recount_superseded
from service.core.models import Episode, Experiment, Job, Metric, SupersededEpisode, SupersededMetric
from service.core.records import recount_episodes
from service.core.types import utcnow
from service.results import exports

FORMAT = "casrl-experiment-export"
#: the newest manifest version this service reads; it writes 1 unless the export holds an archive (2)
VERSION = 2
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
#: the archive of rows a mend replaced (service.core.mending), one file per table
SUPERSEDED_METRIC_COLUMNS = (
    "job_id", "mend_id", "superseded_at", "superseded_by", "attempt", "phase", "episode", "cell", "name", "value",
)
SUPERSEDED_EPISODE_COLUMNS = (
    "job_id", "mend_id", "superseded_at", "superseded_by", "attempt", "phase", "episode", "cell", "params", "created_at",
)
SUPERSEDED_METRICS, SUPERSEDED_EPISODES = "superseded_metrics.csv", "superseded_episodes.csv"


class ExportError(ValueError):
    """A folder that is not a complete, unaltered export, or one that clashes with the store."""


class ArchiveTooLarge(ExportError):
    """An archive that unpacks to more bytes or members than this service accepts."""

    written: int = 0


#: every file an export may list in its manifest (relative to its folder)
_EXPORT_FILE = re.compile(
    r"^(spec\.yaml|jobs\.json|metrics\.csv|episodes\.csv|superseded_metrics\.csv|superseded_episodes\.csv|checkpoints/[A-Za-z0-9][A-Za-z0-9_.-]{0,127}/ckpt-[0-9]{6,}\.pt)$"
)
#: the files every export holds
_REQUIRED = ("spec.yaml", "jobs.json", "metrics.csv", "episodes.csv")


# ----------------------------------------------------------------------------- files
def _atomic_write(path: Path, data: bytes) -> str:
    """Write via a temporary name and a rename; returns the SHA-256 of ``data``."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only still there when the write or the rename failed
    return hashlib.sha256(data).hexdigest()


def _stream_to(path: Path, chunks: Iterator[bytes]) -> tuple[str, int]:
    """Stream ``chunks`` into ``path`` atomically; returns (SHA-256, data lines after the header)."""
    tmp = path.with_name(f".{path.name}.tmp")
    digest, lines = hashlib.sha256(), 0
    try:
        with tmp.open("wb") as fh:
            for chunk in chunks:
                fh.write(chunk)
                digest.update(chunk)
                lines += chunk.count(b"\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only still there when the write or the rename failed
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
                item["superseded_at"], item["cell"] = _iso(item["superseded_at"]), item["cell"] or ""
                if "params" in item:
                    item["params"] = json.dumps(item["params"] or {}, sort_keys=True)
                    item["created_at"] = _iso(item["created_at"])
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
        sha, rows = _stream_to(out / name, _csv_chunks(cols, _superseded_batches(db, model, cols, job_ids)))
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
            files[rel] = {"sha256": _atomic_write(out / rel, latest[1])}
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
    if path.is_symlink() or not path.is_file():
        raise ExportError(f"no {MANIFEST} in the folder: not an export, or one that did not finish")
    try:
        manifest = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"{MANIFEST} is not JSON: {exc}") from exc
    if not isinstance(manifest, dict):
        raise ExportError(f"{MANIFEST} does not hold an object")
    if manifest.get("format") != FORMAT:
        raise ExportError(f"{MANIFEST}: format {manifest.get('format')!r} is not {FORMAT!r}")
    if int(manifest.get("version", 0)) > VERSION:
        raise ExportError(f"{MANIFEST}: version {manifest.get('version')} is newer than this service reads ({VERSION})")
    return manifest


def _inside(root: Path, rel: Any) -> Path:
    """The file ``rel`` of the export in ``root``, confined to it: a name an export holds, no link on the way.

    The check is made on the name first and then on the folder's own entries (``lstat``,
    never following a link), so nothing outside the folder is opened, hashed or even
    looked up, and every refusal reads the same: it never says whether a path exists.
    """
    refused = ExportError(f"{MANIFEST} lists {str(rel)[:200]!r}, which is not a plain file of the export")
    if not isinstance(rel, str) or not _EXPORT_FILE.match(rel):
        raise refused
    parts = rel.split("/")  # no empty, "." or ".." part: _EXPORT_FILE's names start with a letter or digit
    path = root
    for part in parts:
        path = path / part
        if path.is_symlink():
            raise refused
    base = root.resolve()
    resolved = path.resolve()
    if not resolved.is_relative_to(base) or not path.is_file():
        raise refused
    return path


def open_export(root: Path) -> Export:
    """Read and verify an export: every file listed in the manifest, by SHA-256, all inside the folder."""
    root = Path(root)
    manifest = read_manifest(root)
    files = manifest.get("files")
    if not isinstance(files, dict) or any(name not in files for name in _REQUIRED):
        raise ExportError(f"{MANIFEST} must list {', '.join(_REQUIRED)}")
    checked = {rel: _inside(root, rel) for rel in sorted(files)}  # every name before any file is read
    for rel, path in checked.items():
        meta = files[rel]
        if not isinstance(meta, dict) or _sha256(path) != meta.get("sha256"):
            raise ExportError(f"{rel} does not match its SHA-256 in {MANIFEST} (edited or truncated)")
    try:
        jobs = json.loads(checked["jobs.json"].read_text())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ExportError(f"jobs.json is not JSON: {exc}") from exc
    if not isinstance(jobs, list) or not all(isinstance(j, dict) for j in jobs):
        raise ExportError("jobs.json does not hold a list of jobs")
    exp_id = str(manifest["experiment"]["id"])
    safe_component(exp_id)
    for j in jobs:
        safe_component(j["id"])
        if j["id"] != transitions.job_id_for(exp_id, j["env"], j["method"], int(j["seed"])):
            raise ExportError(f"job {j['id']} is not the id of {exp_id}/{j['env']}/{j['method']}/{j['seed']}")
    return Export(root, manifest, jobs)


# ----------------------------------------------------------------------------- the checks POST applies
def _field(loc: Any, renames: dict[str, str] | None = None) -> str:
    """A pydantic error location (or a SpecError field) as a dotted name, with leading parts renamed."""
    text = ".".join(str(p) for p in loc) if isinstance(loc, (tuple, list)) else str(loc)
    for old, new in (renames or {}).items():
        if text == old or text.startswith(old + "."):
            return new + text[len(old):]
    return text


def _refusal(prefix: str, exc: Exception, renames: dict[str, str] | None = None) -> ExportError:
    """An ExportError naming the field, as POST /experiments names it (pydantic's loc or SpecError's field)."""
    from pydantic import ValidationError

    from service.experiments.spec import SpecError

    if isinstance(exc, SpecError):
        return ExportError(f"{prefix}{_field(exc.field, renames)}: {exc.message}")
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        return ExportError(f"{prefix}{_field(err.get('loc', ()), renames)}: {err.get('msg')}")
    return ExportError(f"{prefix}{exc}")


#: a one-job spec's fields, named as the RunSpec names them
_JOB_FIELDS = {"methods.0.overrides": "run_spec.overrides", "methods.0.name": "run_spec.method",
               "methods.0": "run_spec.method", "methods": "run_spec.method", "resources.device": "run_spec.device",
               "resources.threads": "run_spec.threads", "resources": "run_spec", "seeds": "run_spec.seed",
               "episodes": "run_spec.episodes", "preset": "run_spec.preset", "overrides": "run_spec.overrides",
               "grid": "run_spec.overrides", "env": "run_spec.env"}


def _job_as_spec(run: Any) -> Any:
    """The job's RunSpec as the one-job spec POST /experiments would expand it from."""
    from service.experiments.spec import ExperimentSpec

    return ExperimentSpec.model_validate({
        "name": "imported job", "env": run.env, "methods": [{"name": run.method, "overrides": run.overrides}],
        "seeds": [run.seed], "episodes": run.episodes, "preset": run.preset,
        "resources": {"device": run.device, "threads": run.threads},
    })


def check_configs(exp_data: Export) -> None:
    """Every configuration in the export passes what ``POST /experiments`` checks, or ExportError names the field.

    The experiment's spec goes through ``ExperimentSpec`` and ``check_configs``.  Each job's
    RunSpec must be one that spec code expands (a one-job spec of its env, method, seed and
    overrides) and passes the same checks, the size bounds included.  The configuration a
    job row keeps must be what its RunSpec resolves to here; one stored by another library
    version (its run key differs from today's) passes the same size bounds instead.
    """
    from pydantic import ValidationError

    from casrl.spec import RunSpec
    from service.core.contract import resolved_config
    from service.experiments.spec import ExperimentSpec, SpecError

    try:
        spec = ExperimentSpec.model_validate(exp_data.experiment.get("spec"))
        spec.check_configs()
    except (ValidationError, SpecError) as exc:
        raise _refusal("the experiment's spec: ", exc) from exc
    checked: set[str] = set()  # jobs that differ only by seed share one check
    for j in exp_data.jobs:
        prefix = f"jobs.json: job {j['id']}: "
        try:
            run = RunSpec.model_validate(j.get("run_spec"))
        except ValidationError as exc:
            raise _refusal(prefix + "run_spec.", exc) from exc
        if (run.env, run.method, run.seed) != (j["env"], j["method"], int(j["seed"])):
            raise ExportError(f"{prefix}run_spec: its env, method and seed are not the job's")
        key = run.model_copy(update={"seed": 0}).model_dump_json()
        if key not in checked:
            try:
                one = _job_as_spec(run)
                if one.expand()[0].model_dump() != run.model_copy(update={"seed": one.seed_list[0]}).model_dump():
                    raise ExportError(f"{prefix}run_spec: not a job that POST /experiments creates")
                one.check_configs()
            except (ValidationError, SpecError) as exc:
                raise _refusal(prefix, exc, _JOB_FIELDS) from exc
            checked.add(key)
        config = j.get("config")
        if config is None or not j.get("config_matches_run_key", True):
            continue  # not stored (see _job_row): the worker resolves the RunSpec
        if config != resolved_config(run):
            _check_foreign_config(prefix, j, run, config)


def _difference(a: Any, b: Any, path: str = "") -> str | None:
    """The first dotted key where ``a`` and ``b`` differ, with both values (None when equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            found = _difference(a.get(key), b.get(key), f"{path}.{key}" if path else str(key))
            if found is not None:
                return found
        return None
    return None if a == b else f"{path} ({json.dumps(a)[:80]}, here {json.dumps(b)[:80]})"


def _check_foreign_config(prefix: str, j: dict[str, Any], run: Any, config: Any) -> None:
    """A stored configuration other than today's resolution: only from another library version, within bounds."""
    from pydantic import ValidationError

    from casrl.config import Config
    from casrl.registry import method_class
    from service.experiments.spec import SpecError

    if j.get("run_key") == run_key(run):
        where = _difference(config, resolved_config(run)) or "config"
        raise ExportError(f"{prefix}config.{where}: not what its run_spec resolves to, though its run key is this library's")
    try:
        cfg = Config.model_validate(config)
        method_class(run.method).validate_config(cfg)
        one = _job_as_spec(run)
        one._check_size(run.env, 0, one.methods[0], cfg)
    except SpecError as exc:
        raise ExportError(f"{prefix}config: {exc.message}") from exc
    except (ValidationError, ValueError) as exc:
        raise _refusal(prefix + "config.", exc) from exc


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
        "created_at": _parse_time(j.get("created_at")) or now,
        "started_at": _parse_time(j.get("started_at")),
        "finished_at": _parse_time(j.get("finished_at")) or (now if status != j["status"] else None),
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


def _archive_row(row: dict[str, str], jobs_by_id: dict[str, dict[str, Any]], name: str) -> dict[str, Any]:
    """One archive row of the export as the store keeps it; ExportError for a row of no job of the export."""
    if row["job_id"] not in jobs_by_id or row["phase"] not in PHASES:
        raise ExportError(f"{name}: row for an unknown job or phase: {row}")
    if not re.fullmatch(r"[0-9a-f]{1,32}", row["mend_id"] or ""):
        raise ExportError(f"{name}: mend_id {row['mend_id'][:40]!r} is not a mend id")
    superseded_at = _parse_time(row["superseded_at"])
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
        for row in _csv_rows(exp_data.root / name, columns):
            item = _archive_row(row, jobs_by_id, name)
            if model is SupersededMetric:
                item.update(name=row["name"], value=_value(row["value"]))
            else:
                item.update(params=json.loads(row["params"] or "{}"), created_at=_parse_time(row["created_at"]))
            batch.append(item)
            if len(batch) >= _CHUNK:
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
        for row in _csv_rows(exp_data.root / SUPERSEDED_METRICS, SUPERSEDED_METRIC_COLUMNS):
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
    for row in _csv_rows(exp_data.root / "metrics.csv", exports.COLUMNS):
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


__all__ = [
    "ArchiveTooLarge", "Export", "ExportError", "ImportResult", "check_configs", "export_experiment", "import_export",
    "open_export", "read_manifest",
]


# ----------------------------------------------------------------------------- as one archive (HTTP)
#: the largest export POST /experiments/import accepts
MAX_ARCHIVE_BYTES = 2 << 30
#: what an archive may unpack to by default (the settings ``CASRL_IMPORT_MAX_BYTES`` / ``_MEMBERS`` override them)
DEFAULT_IMPORT_MAX_BYTES = 4 << 30
DEFAULT_IMPORT_MAX_MEMBERS = 50_000


def pack(root: Path, target: Path) -> None:
    """An export folder as a gzipped tar (``target``), paths relative to the folder."""
    import tarfile

    with tarfile.open(target, "w:gz") as tar:
        for path in sorted(p for p in root.rglob("*") if p.is_file() and not p.name.startswith(".")):
            tar.add(path, arcname=path.relative_to(root).as_posix(), recursive=False)


class _Capped(io.RawIOBase):
    """The decompressed archive, read through a count: past ``limit`` bytes it raises.

    This bounds everything ``tarfile`` reads (headers and padding included, which it may
    hold in memory), not only the members' contents, so a small archive of long headers
    or zeros cannot expand without limit either.
    """

    def __init__(self, inner: Any, limit: int) -> None:
        self.inner, self.limit, self.count = inner, limit, 0

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        data = self.inner.read(len(buffer))
        self.count += len(data)
        if self.count > self.limit:
            raise ArchiveTooLarge(f"the archive unpacks to more than {self.limit} bytes")
        buffer[: len(data)] = data
        return len(data)


def unpack(
    archive: Path, target: Path, max_bytes: int = DEFAULT_IMPORT_MAX_BYTES, max_members: int = DEFAULT_IMPORT_MAX_MEMBERS
) -> int:
    """Extract an uploaded export into ``target`` (an empty folder); returns the bytes written.

    Only plain files and folders, at safe paths under ``target`` (the 'data' filter; links,
    devices and sparse files are refused).  At most ``max_members`` members and
    ``max_bytes`` bytes of content, counted as the content streams to disk, never taken
    from the headers: past either cap the extraction stops, everything it wrote is removed,
    and :class:`ArchiveTooLarge` says which cap (settings ``CASRL_IMPORT_MAX_BYTES``,
    ``CASRL_IMPORT_MAX_MEMBERS``).
    """
    import gzip
    import tarfile

    target.mkdir(parents=True, exist_ok=True)
    base = target.resolve()
    written, members = 0, 0
    # the tar stream itself (headers, padding) may exceed the content by 1 KiB per member, plus its end blocks
    stream_limit = max_bytes + 1024 * (max_members + 1) + (1 << 20)
    try:
        with gzip.open(archive, "rb") as raw, io.BufferedReader(_Capped(raw, stream_limit), 1 << 16) as capped:
            with tarfile.open(fileobj=capped, mode="r|") as tar:
                for member in tar:
                    members += 1
                    if members > max_members:
                        raise ArchiveTooLarge(f"the archive holds more than {max_members} members")
                    if not (member.isfile() or member.isdir()) or member.issparse():
                        raise ExportError(f"archive refused: {member.name[:200]!r} is not a plain file or folder")
                    try:
                        safe = tarfile.data_filter(member, str(base))  # no absolute path, no '..', no device
                    except tarfile.FilterError as exc:
                        raise ExportError(f"archive refused: {exc}") from exc
                    path = base / safe.name
                    if not path.resolve().is_relative_to(base):
                        raise ExportError(f"archive refused: {member.name[:200]!r} is outside the export")
                    if member.isdir():
                        path.mkdir(parents=True, exist_ok=True)
                        continue
                    path.parent.mkdir(parents=True, exist_ok=True)
                    source = tar.extractfile(member)
                    assert source is not None
                    with path.open("xb") as out:
                        while block := source.read(1 << 20):
                            if written + len(block) > max_bytes:  # checked before the block reaches the disk
                                raise ArchiveTooLarge(f"the archive unpacks to more than {max_bytes} bytes")
                            out.write(block)
                            written += len(block)
    except ArchiveTooLarge as exc:
        _empty(target)
        refused = ArchiveTooLarge(f"{exc} (this service's limit; CASRL_IMPORT_MAX_BYTES / CASRL_IMPORT_MAX_MEMBERS)")
        refused.written = written  # what had reached the disk when it stopped (all of it removed)
        raise refused from None
    except FileExistsError as exc:
        _empty(target)
        raise ExportError("archive refused: it holds a file twice") from exc
    except (tarfile.TarError, EOFError, gzip.BadGzipFile, zlib_error) as exc:
        _empty(target)
        raise ExportError(f"not a gzipped tar archive ({type(exc).__name__}: {exc})") from exc
    except BaseException:
        _empty(target)
        raise
    entries = [p for p in target.iterdir()]
    if len(entries) == 1 and entries[0].is_dir() and not (target / MANIFEST).exists():
        for p in entries[0].iterdir():  # a folder packed with its own name on top
            p.rename(target / p.name)
    return written


def _empty(folder: Path) -> None:
    """Removes what an extraction wrote into ``folder`` (the folder stays)."""
    for entry in folder.iterdir():
        if entry.is_dir() and not entry.is_symlink():
            shutil.rmtree(entry, ignore_errors=True)
        else:
            entry.unlink(missing_ok=True)
