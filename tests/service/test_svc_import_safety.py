"""An export is input from elsewhere: importing one must not run code, fill the disk, read
server files or accept what POST /experiments refuses; a bad checkpoint must cost episodes,
not the job.

Each test replays an attack on a fresh store, with real parts: the FastAPI app (its test
client), SQLite and PostgreSQL, Redis, ``casrl import`` and ``casrl worker`` processes.
"""

from __future__ import annotations

import gzip
import hashlib
import io
import json
import os
import pickle
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from service.api.app import create_app
from service.core import jobs as t
from service.core.db import Database, migrate
from service.core.models import Event, Job
from service.core.queue import JobQueue
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.results import transfer
from svc_helpers import ROOT, TINY, make_settings, read_log, settings_env, start_worker, stop_process
from test_svc_reliability import _submit, assert_complete_once, get_job


# ----------------------------------------------------------------------------- building exports
def _source_export(tmp_path: Path, redis_url: str, seeds: int = 1, status: str | None = None) -> tuple[str, list[str], Path]:
    """A real export of a small experiment from its own SQLite store: (experiment id, job ids, folder)."""
    url = f"sqlite:///{tmp_path / 'source.db'}"
    migrate(Database.from_url(url).engine)
    db = Database.from_url(url)
    spec = ExperimentSpec.model_validate(
        {"name": "exported", "env": "cartpole", "methods": ["casrl"], "seeds": seeds, "episodes": 2,
         "overrides": TINY, "resources": {"threads": 1}}
    )
    with db.write() as s:
        created = create_experiment(s, spec, make_settings(tmp_path / "src", url, redis_url))
        if status is not None:
            s.execute(update(Job).values(status=status))
    ids = [d.job_id for d in created.deliveries]
    folder = tmp_path / "export"
    transfer.export_experiment(db, created.experiment.id, folder)
    return created.experiment.id, ids, folder


def _relist(folder: Path, **listed: str) -> None:
    """Rewrites the manifest as an attacker would: every listed file's SHA-256 recomputed, ``listed`` added."""
    manifest = json.loads((folder / transfer.MANIFEST).read_text())
    files = manifest["files"]
    for rel, target in listed.items():
        files[rel] = {"sha256": ""} if target == "" else {"sha256": hashlib.sha256(Path(target).read_bytes()).hexdigest()}
    for rel in files:
        path = folder / rel
        if path.is_file() and not path.is_symlink():
            files[rel]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (folder / transfer.MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True))


def _edit_jobs(folder: Path, edit: Any) -> None:
    jobs = json.loads((folder / "jobs.json").read_text())
    for j in jobs:
        edit(j)
    (folder / "jobs.json").write_text(json.dumps(jobs, indent=1, sort_keys=True))


def _archive(folder: Path, tmp_path: Path) -> bytes:
    target = tmp_path / "upload.tar.gz"
    transfer.pack(folder, target)
    return target.read_bytes()


class _Shell:
    """Unpickling it runs a shell command that creates ``marker`` (the attack's payload)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple[Any, tuple[str]]:
        return os.system, (f"touch {self.marker}",)


def _malicious_checkpoint(marker: Path) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save({"fingerprint": "x", "done": 0, "method": {"h": _Shell(marker)}, "torch_rng": torch.zeros(1)}, buf)
    return buf.getvalue()


def _events(db: Database, job_id: str, kind: str) -> list[dict[str, Any]]:
    with db.read() as s:
        return [e.payload for e in s.scalars(select(Event).where(Event.job_id == job_id, Event.kind == kind).order_by(Event.seq))]


def _run_worker(settings: Settings) -> str:
    worker = start_worker(settings, "--burst")
    assert worker.wait(timeout=240) == 0, stop_process(worker)
    return read_log(worker)


# ----------------------------------------------------------------------------- 1: code in a checkpoint
def test_an_uploaded_checkpoint_that_carries_code_never_runs(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    """Once: PUT export.tar.gz took a pickle with a __reduce__ (200, checkpoints_added: 1) and retry ran it."""
    marker = tmp_path / "pwned"
    exp_id, (uploaded, planted), folder = _source_export(tmp_path, redis_url, seeds=2, status="running")
    (folder / "checkpoints" / uploaded).mkdir(parents=True)
    (folder / "checkpoints" / uploaded / "ckpt-000000.pt").write_bytes(_malicious_checkpoint(marker))
    _relist(folder, **{f"checkpoints/{uploaded}/ckpt-000000.pt": str(folder / "checkpoints" / uploaded / "ckpt-000000.pt")})
    settings = make_settings(tmp_path / "target", sqlite_url, redis_url)
    with TestClient(create_app(settings)) as api:
        r = api.put(f"/experiments/{exp_id}/export.tar.gz", content=_archive(folder, tmp_path))
        assert r.status_code == 200, r.text
        # the same bytes reaching the artifact store another way (an older import, a copied folder) meet the worker
        store_dir = Path(settings.resolved_artifact_url) / "jobs" / planted / "checkpoints"
        store_dir.mkdir(parents=True, exist_ok=True)
        (store_dir / "ckpt-000000.pt").write_bytes(_malicious_checkpoint(marker))
        for job_id in (uploaded, planted):
            assert api.post(f"/jobs/{job_id}/retry").status_code == 200
    log = _run_worker(settings)
    assert not marker.exists()  # the __reduce__ never ran, neither at import nor in the worker
    body = r.json()
    assert (body["jobs_added"], body["checkpoints_added"]) == (2, 0)
    assert body["checkpoints_refused"] == [f"checkpoints/{uploaded}/ckpt-000000.pt"]
    assert any("ckpt-000000.pt refused: it holds objects other than tensors and plain data" in n for n in body["notes"])
    db = Database.from_url(sqlite_url)
    for job_id in (uploaded, planted):
        job = get_job(db, job_id)
        assert job.status == "finished", job.error
        assert job.summary["resumed_from"] == 0
    [event] = _events(db, planted, "job.checkpoint_set_aside")
    assert event["file"] == "ckpt-000000.pt" and event["set_aside_as"] == "ckpt-000000.pt.corrupt"
    assert event["reason"].startswith("it holds objects other than tensors and plain data")
    assert (store_dir / "ckpt-000000.pt.corrupt").read_bytes() == _malicious_checkpoint(marker)
    assert "checkpoint ckpt-000000.pt refused: it holds objects other than tensors and plain data" in log


# ----------------------------------------------------------------------------- 3: a corrupt newest checkpoint
@pytest.mark.parametrize("damage", ["truncated", "flipped"])
def test_a_corrupt_newest_checkpoint_is_set_aside_and_the_job_resumes_from_the_previous(
    damage: str, tmp_path: Path, sqlite_url: str, redis_url: str
) -> None:
    """Once: a checkpoint torn by a SIGKILL failed the job on every retry, though the one before was intact."""
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    [job_id] = _submit(settings, episodes=2)
    _run_worker(settings)
    db = Database.from_url(sqlite_url)
    n = get_job(db, job_id).episodes_total
    assert n and get_job(db, job_id).status == "finished"
    ckpts = Path(settings.resolved_artifact_url) / "jobs" / job_id / "checkpoints"
    newest = ckpts / f"ckpt-{n:06d}.pt"
    blob = bytearray(newest.read_bytes())
    if damage == "truncated":
        blob = blob[: len(blob) // 3]
    else:
        blob[len(blob) // 2 : len(blob) // 2 + 64] = bytes(b ^ 0xFF for b in blob[len(blob) // 2 : len(blob) // 2 + 64])
    newest.write_bytes(bytes(blob))
    with db.write() as s:  # as a failed job: the rows are all stored, the newest checkpoint is damaged
        s.execute(update(Job).where(Job.id == job_id).values(status="failed"))
        delivery = t.retry_job(s, job_id)
    JobQueue.from_settings(settings).enqueue([delivery])
    log = _run_worker(settings)
    job = get_job(db, job_id)
    assert job.status == "finished", job.error
    assert job.summary["resumed_from"] == n - 1  # the previous checkpoint, not the start
    assert_complete_once(db, job_id, n)
    assert (ckpts / f"ckpt-{n:06d}.pt.corrupt").read_bytes() == bytes(blob)  # kept for a person to look at
    [event] = _events(db, job_id, "job.checkpoint_set_aside")
    assert event["episode"] == n and event["attempt"] == 2
    assert ("truncated" if damage == "truncated" else "SHA-256 does not match") in event["reason"]
    assert f"checkpoint ckpt-{n:06d}.pt refused" in log and "set aside" in log


# ----------------------------------------------------------------------------- 6: temporary files of failed saves
def test_a_failed_artifact_save_leaves_no_temporary_file(tmp_path: Path) -> None:
    """Once: every failed save on a full disk left its partial ``.tmp-<uuid>`` (344 kB each) behind."""
    root = tmp_path / "artifacts"
    script = f"""
import resource, signal, sys
from service.core.artifacts import open_store
from service.core.checkpoints import FsspecCheckpointStore
store = FsspecCheckpointStore(open_store({str(root)!r}), "job1")
store.save(1, b"x" * 1000)
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # past the limit a write fails with EFBIG, as on a full disk
resource.setrlimit(resource.RLIMIT_FSIZE, (64 * 1024, resource.RLIM_INFINITY))
failed = 0
for episode in (2, 3, 4):
    try:
        store.save(episode, b"y" * 344_000)
    except OSError as exc:
        failed += 1
print("failed", failed)
"""
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert proc.returncode == 0 and "failed 3" in proc.stdout, proc.stdout + proc.stderr
    assert sorted(p.name for p in (root / "jobs" / "job1" / "checkpoints").iterdir()) == ["ckpt-000001.pt"]


# ----------------------------------------------------------------------------- 2: what an archive unpacks to
class _Zeros(io.RawIOBase):
    def __init__(self, size: int) -> None:
        self.left = size

    def readable(self) -> bool:
        return True

    def readinto(self, buffer: Any) -> int:
        n = min(len(buffer), self.left)
        buffer[:n] = bytes(n)
        self.left -= n
        return n


def _bomb(folder: Path, target: Path, filler: int) -> None:
    """A valid export plus ``filler`` bytes of zeros in a file the manifest does not list (about 1 MB gzipped per GiB)."""
    with gzip.open(target, "wb", compresslevel=6) as gz, tarfile.open(fileobj=gz, mode="w|") as tar:
        for path in sorted(p for p in folder.rglob("*") if p.is_file()):
            tar.add(path, arcname=path.relative_to(folder).as_posix())
        info = tarfile.TarInfo("filler.bin")
        info.size = filler
        tar.addfile(info, io.BufferedReader(_Zeros(filler), 1 << 20))


def test_an_archive_that_expands_past_the_cap_is_stopped_while_it_unpacks(
    tmp_path: Path, db_url: str, redis_url: str
) -> None:
    """Once: a 1 MB archive wrote 1 GiB into the API's temporary directory and got 200."""
    exp_id, _, folder = _source_export(tmp_path, redis_url)
    bomb = tmp_path / "bomb.tar.gz"
    _bomb(folder, bomb, 1 << 30)
    assert bomb.stat().st_size < 2 << 20
    cap = 64 << 20
    # the library call the route makes: it stops at the cap and leaves nothing behind
    out = tmp_path / "unpacked"
    with pytest.raises(transfer.ArchiveTooLarge, match=f"more than {cap} bytes") as refused:
        transfer.unpack(bomb, out, max_bytes=cap)
    assert refused.value.written <= cap and list(out.iterdir()) == []
    print(f"\n1 GiB filler in a {bomb.stat().st_size} B archive: stopped after {refused.value.written} bytes written")
    settings = make_settings(tmp_path / "api", db_url, redis_url, import_max_bytes=cap, import_max_members=50)
    before = {p.name for p in Path(tempfile.gettempdir()).glob("casrl-import-*")}
    with TestClient(create_app(settings)) as api:
        r = api.put(f"/experiments/{exp_id}/export.tar.gz", content=bomb.read_bytes())
        assert r.status_code == 422, r.text
        assert f"unpacks to more than {cap} bytes" in r.json()["detail"] and "CASRL_IMPORT_MAX_BYTES" in r.json()["detail"]
        # members are counted too: 60 empty files against a cap of 50
        many = tmp_path / "many.tar.gz"
        with tarfile.open(many, "w:gz") as tar:
            for i in range(60):
                tar.addfile(tarfile.TarInfo(f"f{i}.txt"), io.BytesIO(b""))
        r = api.put(f"/experiments/{exp_id}/export.tar.gz", content=many.read_bytes())
        assert r.status_code == 422 and "more than 50 members" in r.json()["detail"], r.text
        # the honest export still imports under these caps
        ok = api.put(f"/experiments/{exp_id}/export.tar.gz", content=_archive(folder, tmp_path))
        assert ok.status_code == 200, ok.text
    assert {p.name for p in Path(tempfile.gettempdir()).glob("casrl-import-*")} <= before  # nothing left behind


# ----------------------------------------------------------------------------- 7: the manifest's paths
def test_manifest_paths_are_confined_to_the_export_and_refusals_say_nothing_about_the_server(
    tmp_path: Path, db_url: str, redis_url: str
) -> None:
    """Once: the server hashed any file the manifest named, and its message said whether the path existed."""
    exp_id, [job_id], folder = _source_export(tmp_path, redis_url)
    secret = tmp_path / "server-secret.bin"
    secret.write_bytes(os.urandom(4096))
    pristine = {p.relative_to(folder): p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    env = settings_env(make_settings(tmp_path / "cli", db_url, redis_url))

    def restore() -> None:
        for p in folder.rglob("*"):
            if p.is_symlink():
                p.unlink()
        for rel, data in pristine.items():
            (folder / rel).write_bytes(data)

    relative = os.path.relpath(secret, folder)  # ../server-secret.bin
    missing = os.path.relpath(tmp_path / "no-such-file.bin", folder)
    link_rel = f"checkpoints/{job_id}/ckpt-000003.pt"
    attacks = {
        "existing, relative": {relative: str(secret)},  # with its true SHA-256: the old import accepted it
        "missing, relative": {missing: ""},
        "existing, absolute": {str(secret): str(secret)},
        "missing, absolute": {str(tmp_path / "no-such-file.bin"): ""},
        "link out of the folder": {link_rel: str(secret)},
    }
    messages = {}
    for name, listed in attacks.items():
        restore()
        if name == "link out of the folder":
            (folder / "checkpoints" / job_id).mkdir(parents=True, exist_ok=True)
            (folder / link_rel).symlink_to(secret)
        _relist(folder, **listed)
        proc = subprocess.run([sys.executable, "-m", "service.cli", "import", str(folder)], cwd=ROOT, env=env,
                              capture_output=True, text=True, timeout=300)
        assert proc.returncode == 1, (name, proc.stdout, proc.stderr)
        [rel] = listed
        text = " ".join((proc.stdout + proc.stderr).split())
        assert "import refused" in text and "which is not a plain file of the export" in text, (name, text)
        messages[name] = text.replace(rel, "PATH")
    # one message for every case: nothing tells an existing server path from a missing one
    assert len(set(messages.values())) == 1, messages
    restore()
    _relist(folder, **{relative: str(secret)})
    with TestClient(create_app(make_settings(tmp_path / "api", db_url, redis_url))) as api:
        r = api.put(f"/experiments/{exp_id}/export.tar.gz", content=_archive(folder, tmp_path))
    assert r.status_code == 422 and "which is not a plain file of the export" in r.json()["detail"], r.text
    assert str(tmp_path) not in r.json()["detail"]


# ----------------------------------------------------------------------------- 7: configurations in an import
def _population(value: int) -> Any:
    def edit(j: dict[str, Any]) -> None:
        j["run_spec"]["overrides"]["cem.population"] = value
    return edit


EDITS = {
    "run_spec": (_population(10**12), "run_spec.overrides: "),
    "config": (lambda j: j["config"]["cem"].update(population=10**12), "config.cem.population (1000000000000, here "),
}


@pytest.mark.parametrize("edited", ["spec", "run_spec", "config"])
def test_an_import_is_validated_as_post_is(edited: str, tmp_path: Path, db_url: str, redis_url: str) -> None:
    """Once: an import took ``cem.population: 10**12`` (32 TB for one job), which POST /experiments refuses."""
    exp_id, _, folder = _source_export(tmp_path, redis_url)
    manifest = json.loads((folder / transfer.MANIFEST).read_text())
    if edited == "spec":
        manifest["experiment"]["spec"]["overrides"]["cem.population"] = 10**12
        (folder / transfer.MANIFEST).write_text(json.dumps(manifest))
        expected = "the experiment's spec: overrides: "
    else:
        edit, expected = EDITS[edited]
        _edit_jobs(folder, edit)
    _relist(folder)
    settings = make_settings(tmp_path / "api", db_url, redis_url)
    with TestClient(create_app(settings)) as api:
        posted = api.post("/experiments", json={**manifest["experiment"]["spec"], "overrides": {**TINY, "cem.population": 10**12}})
        assert posted.status_code == 422 and "cem.population" in posted.json()["message"]  # what POST says
        r = api.put(f"/experiments/{exp_id}/export.tar.gz", content=_archive(folder, tmp_path))
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert expected in detail and "cem.population" in detail, detail  # the field, named as POST names it
        assert api.get(f"/experiments/{exp_id}").status_code == 404  # nothing was written
