"""Outages of the service's dependencies: real processes, real faults, nothing faked.

Each test stages one fault that once cost jobs or answered 500s: a PostgreSQL server
stopped mid-job (a private cluster, ``pg_ctl stop``), SQLite on a full disk and an
artifact store on a full disk (small tmpfs mounts), and a lone surrogate echoed by the
422 handler.  The workers are ``casrl worker`` subprocesses running real cart-pole jobs.
The outages are a few seconds long, with the outage bound configured proportionally;
``bench/chaos.py`` (run here in its ``--short`` form) stages the same faults in one go,
and its full form the 60 s ones.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import uvicorn
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core import queries
from service.core.db import Database, make_engine, migrate
from service.core.identity import adopt_artifact_root
from service.core.models import Job
from service.core.settings import Settings
from svc_helpers import ROOT, free_port, make_settings, read_log, require_or_skip, start_worker, stop_process, wait_until
from test_svc_workers import assert_metrics_exactly_once, expected_episodes, submit

sys.path.insert(0, str(ROOT / "bench"))
from chaos import PrivatePostgres, Tmpfs  # noqa: E402

pytestmark = pytest.mark.timeout(300)
LONG = {"env.episode_steps": 25}


def job(settings: Settings, job_id: str) -> Job:
    with Database.from_url(settings.resolved_database_url).read() as s:
        found = queries.get_job(s, job_id)
    assert found is not None
    return found


@pytest.fixture
def private_pg() -> Iterator[PrivatePostgres]:
    """A PostgreSQL cluster of this test's own, so stopping it harms nobody else."""
    if not PrivatePostgres.available():
        require_or_skip("no PostgreSQL 15 binaries to start a private cluster")
    pg = PrivatePostgres()
    try:
        pg.start()
        migrate(make_engine(pg.url))
        yield pg
    finally:
        pg.remove()


@pytest.fixture
def mount_ok() -> None:
    if not Tmpfs.available():
        require_or_skip("a full disk is staged on a tmpfs mount, which needs root")


def test_a_postgres_outage_longer_than_the_old_retries_costs_no_job_a_life(
    tmp_path: Path, private_pg: PrivatePostgres, redis_url: str
) -> None:
    """Once: the metrics write gave up after 6.2 s, the horse died with its row 'running', and
    after three such outages the job failed ('lost 3 time(s)') with no worker lost.  Every
    endpoint answered a plain-text 500 meanwhile.

    The outage here (8 s) outlasts the old retries and the reaper's timeout (3 s) alike;
    the bound is 30 s (production: 300 s against a 60 s outage).
    """
    settings = make_settings(tmp_path, private_pg.url, redis_url, db_outage_s=30.0)
    bound = "30"
    [job_id] = submit(settings, episodes=10, **LONG)
    n = expected_episodes(10, **LONG)
    worker = start_worker(settings, "--name", f"pg-outage-{os.getpid()}",
                          CASRL_DB_OUTAGE_S=bound)
    try:
        with TestClient(create_app(settings, reaper=False), raise_server_exceptions=False) as api:
            wait_until(lambda: job(settings, job_id).episodes_done >= 2, timeout=180, what="two stored episodes")
            assert job(settings, job_id).status == "running"
            private_pg.stop()
            stopped = time.monotonic()
            answers = []
            while time.monotonic() - stopped < 8.0:
                answers.append(api.get("/experiments"))
                health = api.get("/health")
                time.sleep(0.5)
            private_pg.start()
            assert answers and all(r.status_code == 503 for r in answers), [(r.status_code, r.text[:200]) for r in answers]
            assert all(r.json()["dependency"] == "database" for r in answers)
            assert health.status_code == 503 and not health.json()["database"]["ok"]
            done = wait_until(lambda: (j := job(settings, job_id)).status in ("finished", "failed") and j,
                              timeout=180, interval=0.5, what="the job to end")
            assert api.get("/health").json()["database"]["ok"]
    finally:
        log = stop_process(worker)
    assert done.status == "finished", (done.error, log[-3000:])
    # the same execution rode the outage out: not declared lost, not restarted, fencing token unchanged
    assert (done.attempt, done.lost_count) == (1, 0), log[-3000:]
    assert "answers again" in log
    assert_metrics_exactly_once(settings, job_id, n)


def test_sqlite_on_a_full_disk_holds_the_job_and_answers_503(tmp_path: Path, redis_url: str, mount_ok: None) -> None:
    """Once: workers took queued jobs off Redis and dropped them (rows queued, no error, for
    4+ minutes), /health said 200 'ok' and POST /experiments answered 500."""
    disk = Tmpfs(tmp_path / "disk", "32m")
    try:
        url = f"sqlite:///{disk.path / 'casrl.db'}"
        migrate(make_engine(url))
        settings = make_settings(tmp_path, url, redis_url, db_outage_s=60.0)
        adopt_artifact_root(Database.from_url(url), settings.resolved_artifact_url)
        [job_id] = submit(settings, episodes=2)
        with sqlite3.connect(disk.path / "casrl.db") as conn:  # an empty WAL: the next write needs new space
            conn.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        disk.fill()
        worker = start_worker(settings, CASRL_DB_OUTAGE_S="60")
        try:
            with TestClient(create_app(settings, reaper=False), raise_server_exceptions=False) as api:
                health = api.get("/health")
                assert health.status_code == 503 and not health.json()["database"]["ok"], health.text
                spec = {"name": "full", "env": "cartpole", "methods": ["casrl"], "seeds": [3], "episodes": 1}
                r = api.post("/experiments", json=spec)
                assert r.status_code == 503 and r.json()["dependency"] == "database", r.text[:300]
                wait_until(lambda: "claiming its row" in read_log(worker), timeout=120, interval=0.5,
                           what="the worker to say why it cannot claim the job")
                time.sleep(3.0)  # the disk stays full a while longer: the job must be held, not dropped
                assert job(settings, job_id).status == "queued"
                disk.free()
                done = wait_until(lambda: (j := job(settings, job_id)).status in ("finished", "failed") and j,
                                  timeout=180, interval=0.5, what="the job to end")
                assert api.get("/health").status_code == 200
        finally:
            log = stop_process(worker)
        assert done.status == "finished", (done.error, log[-3000:])
        assert (done.attempt, done.lost_count) == (1, 0), log[-3000:]  # claimed by the worker that held it
        assert "database or disk is full" in log
        assert_metrics_exactly_once(settings, job_id, expected_episodes(2))
    finally:
        disk.unmount()


def test_a_full_artifact_store_pauses_the_job_and_health_leaves_no_file(
    tmp_path: Path, sqlite_url: str, redis_url: str, mount_ok: None
) -> None:
    """Once: a full (or read-only) artifact store failed the job at its next checkpoint, with
    no retry, and every /health call left an empty temporary file in the store."""
    store = Tmpfs(tmp_path / "store", "16m")
    try:
        settings = make_settings(tmp_path, sqlite_url, redis_url, artifact_url=str(store.path),
                                 artifact_outage_s=60.0)
        [job_id] = submit(settings, episodes=10, **LONG)
        worker = start_worker(settings, CASRL_ARTIFACT_OUTAGE_S="60")
        try:
            with TestClient(create_app(settings, reaper=False), raise_server_exceptions=False) as api:
                wait_until(lambda: job(settings, job_id).episodes_done >= 2, timeout=180, what="two stored episodes")
                store.fill()
                wait_until(lambda: "(artifact store)" in read_log(worker), timeout=120, interval=0.5,
                           what="a checkpoint save to wait for the store")
                before = {p for p in store.path.rglob("*") if p.is_file()}
                for _ in range(5):
                    health = api.get("/health")
                    assert health.status_code == 503 and not health.json()["store"]["ok"], health.text
                probes = {p for p in store.path.rglob("*") if p.is_file()} - before
                assert not probes, probes
                time.sleep(2.0)
                assert job(settings, job_id).status == "running"  # paused, not failed
                store.free()
                done = wait_until(lambda: (j := job(settings, job_id)).status in ("finished", "failed") and j,
                                  timeout=180, interval=0.5, what="the job to end")
                assert api.get("/health").status_code == 200
                assert not list(store.path.glob("health-probe-*"))
        finally:
            log = stop_process(worker)
        assert done.status == "finished", (done.error, log[-3000:])
        assert (done.attempt, done.lost_count) == (1, 0)
        assert_metrics_exactly_once(settings, job_id, expected_episodes(10, **LONG))
    finally:
        store.unmount()


def test_a_lone_surrogate_is_a_422_and_the_connection_survives(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    """Once: ``"name": "\\ud800"`` made the 422 handler crash into a 500 (UTF-8 cannot encode it)."""
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    try:
        wait_until(lambda: srv.started, timeout=20, what="uvicorn")
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=30) as http:
            for body in ('{"name":"\\ud800","env":"cartpole","methods":["casrl"]}',
                         '{"name":"x","env":"cartpole","methods":["casrl"],"overrides":{"\\udfff.a":1}}'):
                r = http.post("/experiments", content=body, headers={"content-type": "application/json"})
                assert r.status_code == 422, (body, r.status_code, r.text[:300])
                answer = json.loads(r.text)
                assert answer["message"] and "\\ud" in r.text.lower()  # the offending input, escaped
                assert http.get("/health").status_code in (200, 503)  # the same connection still works
    finally:
        srv.should_exit = True
        thread.join(timeout=10)


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_chaos_short_loses_and_duplicates_nothing(mount_ok: None) -> None:
    """``bench/chaos.py --short``: every fault once against a real stack, its one JSON line checked."""
    if not PrivatePostgres.available():
        require_or_skip("no PostgreSQL 15 binaries to start a private cluster")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "chaos.py"), "--short"], capture_output=True,
                         text=True, timeout=580, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    for stage in ("postgres", "artifact_full", "artifact_readonly", "redis", "sqlite_full"):
        assert result[stage]["job_status"] == "finished", (stage, result[stage])
        if stage != "sqlite_full":  # that stage's job is queued at the fault by design (a worker's claim is the test)
            assert result[stage]["running_at_fault"], (stage, "the fault missed the job", result[stage])
        assert result[stage]["lost_count"] == 0, (stage, result[stage])
    assert result["total"]["episodes_lost"] == result["total"]["episodes_duplicated"] == 0, result
    assert result["total"]["jobs_failed"] == 0 and result["total"]["500s"] == 0, result
    assert result["postgres"]["503_dependencies"].get("database", 0) > 0, result["postgres"]
    assert result["sqlite_full"]["submit_during_fault"] == {"503": 1}, result["sqlite_full"]
    assert result["artifact_full"]["artifact_files_left_by_health"] == 0, result["artifact_full"]
