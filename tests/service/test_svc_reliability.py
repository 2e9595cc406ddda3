"""No result is ever lost: real processes killed at the worst moments.

Each test covers one failure that once lost or stranded results: a SIGKILLed worker
under ``casrl up`` (its horse orphaned, its rows gone), a killed embedded Redis, two
deployments on one Redis, a worker pointed at the wrong store, a checkpoint ahead of
the stored rows, a database handle inherited across ``fork()``, NaN in a request body,
and absurd sizes.  Everything is real: ``casrl up`` and ``casrl worker`` subprocesses,
Redis, SQLite, uvicorn over a socket.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
from collections import Counter
from pathlib import Path

import httpx
import pytest
import uvicorn
import yaml
from sqlalchemy import delete, select

from service.api.app import create_app
from service.core.queue import JobQueue
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.core import jobs as t
from service.core import queries
from service.core.db import Database
from service.core.models import Episode, Job, Metric
from svc_helpers import (
    ROOT,
    TINY,
    alive,
    descendants,
    free_port,
    make_settings,
    reap,
    rq_queue,
    spawn_up,
    start_worker,
    stop_process,
    wait_until,
)

#: fast failure detection for the stack tests, with margins that busy cores do not eat
FAST = {"CASRL_HEARTBEAT_S": "0.5", "CASRL_CONTROL_POLL_S": "0.2", "CASRL_REAPER_TIMEOUT_S": "8",
        "CASRL_REAPER_INTERVAL_S": "1"}
LONG = {**TINY, "env.episode_steps": 25}


def planned(episodes: int, **overrides: object) -> int:
    from casrl import RunSpec
    from casrl.run import build_schedule, resolve_config

    spec = RunSpec(env="cartpole", method="casrl", episodes=episodes, overrides={**TINY, **overrides})
    return len(build_schedule(resolve_config(spec), "cartpole", 0, True))


def db_of(data: Path) -> Database:
    return Database.from_url(f"sqlite:///{data / 'casrl.db'}")


def get_job(db: Database, job_id: str) -> Job:
    with db.read() as s:
        job = queries.get_job(s, job_id)
    assert job is not None
    return job


def assert_complete_once(db: Database, job_id: str, n: int) -> None:
    """Every planned episode stored, each metric row exactly once."""
    with db.read() as s:
        rows = s.execute(select(Metric.phase, Metric.episode, Metric.cell, Metric.name).where(Metric.job_id == job_id)).all()
        eps = s.execute(select(Episode.phase, Episode.episode, Episode.cell).where(Episode.job_id == job_id)).all()
    assert rows and max(Counter(rows).values()) == 1
    assert len(eps) == len(set(eps)) == n
    job = get_job(db, job_id)
    assert job.episodes_done == n
    assert sum(job.summary[p]["episodes"] for p in ("pretrain", "adapt", "eval")) == n  # from the stored rows


def up_submit(url: str, episodes: int = 10, seeds: int = 1) -> list[str]:
    spec = {"env": "cartpole", "methods": ["casrl"], "seeds": seeds, "episodes": episodes, "overrides": LONG,
            "resources": {"threads": 1}}
    r = httpx.post(f"{url}/experiments", json=spec, timeout=30)
    assert r.status_code == 201, r.text
    return [j["id"] for j in r.json()["jobs"]]


def healthy(url: str, workers: int = 1) -> bool:
    try:
        h = httpx.get(f"{url}/health", timeout=3).json()
        return h["status"] == "ok" and h["workers"] >= workers
    except (httpx.HTTPError, ValueError, KeyError):
        return False


def horse_pid(job: Job) -> int:
    """The work-horse running ``job`` (older rows kept it in ``worker`` as host:pid)."""
    pid = getattr(job, "worker_pid", None)
    return int(pid) if pid else int(str(job.worker).rsplit(":", 1)[1])


def parent_of(pid: int) -> int:
    return int(Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[1])


# ---------------------------------------------------------------------------- casrl up


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_sigkilled_worker_under_up_is_replaced_and_its_job_completes(tmp_path: Path) -> None:
    """Once: the stack stopped in 0.1 s, the horse ran on orphaned, the job 'finished' with 13 of 51 episodes."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    up = spawn_up(tmp_path, "--workers", "2", "--port", str(port), **FAST)
    try:
        wait_until(lambda: healthy(url, 2), timeout=120, interval=0.5, what="casrl up with 2 workers")
        [job_id] = up_submit(url)
        db = db_of(tmp_path / "casrl-data")
        n = planned(10, **{"env.episode_steps": 25})
        wait_until(lambda: get_job(db, job_id).episodes_done >= 3, timeout=150, interval=0.3, what="a few episodes")
        job = get_job(db, job_id)
        assert job.status == "running"
        stored_at_kill = job.episodes_done
        horse = horse_pid(job)
        worker = parent_of(horse)
        killed_at = time.monotonic()
        os.kill(worker, signal.SIGKILL)
        wait_until(lambda: not alive(horse), timeout=15, what="the orphaned horse to die")
        wait_until(lambda: (j := get_job(db, job_id)).attempt == 2 and j.status != "queued", timeout=120,
                   interval=0.1, what="the job to resume")
        resumed_s = time.monotonic() - killed_at
        done = wait_until(lambda: (j := get_job(db, job_id)).status in ("finished", "failed") and j,
                          timeout=240, interval=0.5, what="the job to finish after the kill")
        assert done.status == "finished", (done.error, (tmp_path / "up.log").read_text()[-3000:])
        assert done.attempt == 2 and done.lost_count == 1
        # the newest checkpoint may trail the stored rows by the episode in flight (rows first, then the checkpoint)
        assert done.summary["resumed_from"] >= stored_at_kill - 1
        assert_complete_once(db, job_id, n)
        assert up.poll() is None  # the stack keeps serving
        wait_until(lambda: healthy(url, 2), timeout=60, interval=0.5, what="two workers again")
        assert done.worker.startswith("worker-")  # the worker's name, not host:pid
        assert done.artifact_url == str((tmp_path / "casrl-data" / "artifacts").resolve())
        print(f"kill -> resumed in {resumed_s:.1f}s, -> finished in {time.monotonic() - killed_at:.1f}s; "
              f"{n} of {n} episodes stored once")
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=120) == 0
    finally:
        log = reap(up)
    assert "exited with -9" in log and "released" in log


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_killed_embedded_redis_is_restarted_and_no_job_is_lost(tmp_path: Path) -> None:
    """Once: a worker exited, the stack stopped, the horses were orphaned and Redis left a zombie.

    No REDIS_URL here: ``casrl up`` must use its own embedded Redis, not the one that
    answers on 6379.
    """
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    up = spawn_up(tmp_path, "--workers", "1", "--port", str(port), REDIS_URL="", **FAST)
    try:
        wait_until(lambda: healthy(url, 1), timeout=120, interval=0.5, what="casrl up")
        log = (tmp_path / "up.log").read_text()
        assert "embedded redis-server" in log, log[-2000:]
        job_ids = up_submit(url, episodes=6, seeds=2)  # one runs, one waits in Redis
        db = db_of(tmp_path / "casrl-data")
        wait_until(lambda: any(get_job(db, j).episodes_done >= 2 for j in job_ids), timeout=150, interval=0.3,
                   what="the first job to run")
        [redis_pid] = [p for p in descendants(up.pid) if b"redis-server" in Path(f"/proc/{p}/cmdline").read_bytes()]
        os.kill(redis_pid, signal.SIGKILL)
        for j in job_ids:
            done = wait_until(lambda j=j: (x := get_job(db, j)).status in ("finished", "failed") and x,
                              timeout=300, interval=0.5, what=f"job {j}")
            assert done.status == "finished", done.error
            assert_complete_once(db, j, planned(6, **{"env.episode_steps": 25}))
        assert up.poll() is None
        assert not alive(redis_pid)  # reaped, not a zombie
        wait_until(lambda: healthy(url, 1), timeout=60, interval=0.5, what="health after the restart")
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=120) == 0
    finally:
        log = reap(up)
    assert "redis-server exited" in log


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_ctrl_c_while_a_job_runs_checkpoints_requeues_and_leaves_no_process(tmp_path: Path) -> None:
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    up = spawn_up(tmp_path, "--workers", "1", "--port", str(port), **FAST)
    try:
        wait_until(lambda: healthy(url, 1), timeout=120, interval=0.5, what="casrl up")
        [job_id] = up_submit(url)
        db = db_of(tmp_path / "casrl-data")
        wait_until(lambda: get_job(db, job_id).episodes_done >= 2, timeout=150, interval=0.3, what="two episodes")
        horse = horse_pid(get_job(db, job_id))
        everything = descendants(up.pid)
        assert horse in everything
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=120) == 0
    finally:
        log = reap(up)
    time.sleep(0.5)
    assert not [p for p in everything if alive(p)], log[-3000:]
    job = get_job(db, job_id)
    assert job.status == "queued" and job.attempt == 2 and job.lost_count == 0, (job.status, job.error)
    ckpts = list((tmp_path / "casrl-data" / "artifacts" / "jobs" / job_id / "checkpoints").glob("ckpt-*.pt"))
    assert ckpts and max(int(p.stem.split("-")[1]) for p in ckpts) >= 2


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_readme_quick_start(tmp_path: Path) -> None:
    """``casrl up --workers 2 --submit examples/cartpole-smoke.yaml``, as the README gives it."""
    port = free_port()
    up = spawn_up(tmp_path, "--workers", "2", "--port", str(port), "--submit", str(ROOT / "examples" / "cartpole-smoke.yaml"))
    try:
        assert up.wait(timeout=400) == 0, (tmp_path / "up.log").read_text()[-3000:]
    finally:
        log = reap(up)
    assert "status: finished" in log and "summary" in log and "casrl up: stopped" in log
    db = db_of(tmp_path / "casrl-data")
    with db.read() as s:
        jobs = s.scalars(select(Job)).all()
    assert len(jobs) == 4 and {j.status for j in jobs} == {"finished"}
    for j in jobs:
        assert j.episodes_done == j.episodes_total == j.summary["episodes"]


# ---------------------------------------------------------------------------- namespaces


def _submit(settings: Settings, seeds: int = 1, episodes: int = 2, **overrides: object) -> list[str]:
    spec = ExperimentSpec.model_validate(
        {"name": "r", "env": "cartpole", "methods": ["casrl"], "seeds": seeds, "episodes": episodes,
         "overrides": {**TINY, **overrides}, "resources": {"threads": 1}}
    )
    db = Database.from_url(settings.resolved_database_url)
    with db.write() as s:
        created = create_experiment(s, spec, settings)
    JobQueue.from_settings(settings).enqueue(created.deliveries)
    return [d.job_id for d in created.deliveries]


def _store(tmp_path: Path, name: str, redis_url: str, **extra: object) -> Settings:
    from service.core.db import get_engine, migrate

    (tmp_path / name).mkdir()
    url = f"sqlite:///{tmp_path / name / 'casrl.db'}"
    migrate(get_engine(url))
    return make_settings(tmp_path / name, url, redis_url, **extra)


def test_two_stores_on_one_redis_never_take_each_others_jobs(tmp_path: Path, redis_url: str) -> None:
    """Once: stack B's worker took stack A's job, logged 'stale or cancelled: skipped' and acked it."""
    a = _store(tmp_path, "a", redis_url)
    b = _store(tmp_path, "b", redis_url)
    [job_id] = _submit(a)
    other = start_worker(b, "--burst")
    try:
        assert other.wait(timeout=120) == 0, stop_process(other)
    finally:
        log = stop_process(other)
    assert "skipped" not in log
    assert rq_queue(a).job_ids == [f"{job_id}-a1"]  # still waiting for A's workers
    job = get_job(Database.from_url(a.resolved_database_url), job_id)
    assert (job.status, job.attempt) == ("queued", 1)
    own = start_worker(a, "--burst")
    assert own.wait(timeout=150) == 0, stop_process(own)
    assert get_job(Database.from_url(a.resolved_database_url), job_id).status == "finished"


def test_a_worker_with_the_wrong_store_refuses_loudly(tmp_path: Path, redis_url: str) -> None:
    """Once: a worker without DATABASE_URL (or ARTIFACT_URL) ran, acked jobs and reported nothing."""
    deployment = _store(tmp_path, "deployment", redis_url)
    [job_id] = _submit(deployment)
    first = start_worker(deployment, "--burst")  # announces the deployment and records its artifact root
    assert first.wait(timeout=150) == 0, stop_process(first)
    # no DATABASE_URL: a fresh SQLite file under the working directory's data dir
    stray = make_settings(tmp_path / "stray", f"sqlite:///{tmp_path / 'stray' / 'casrl.db'}", redis_url)
    no_db = start_worker(stray, "--burst")
    assert no_db.wait(timeout=90) == 2, stop_process(no_db)
    assert "refuses to start" in stop_process(no_db) and "DATABASE_URL" in stop_process(no_db)
    # the right database, its own artifact directory
    elsewhere = start_worker(deployment, "--burst", ARTIFACT_URL=str(tmp_path / "elsewhere"))
    assert elsewhere.wait(timeout=90) == 2, stop_process(elsewhere)
    assert "ARTIFACT_URL" in stop_process(elsewhere)
    job = get_job(Database.from_url(deployment.resolved_database_url), job_id)
    assert job.status == "finished" and job.artifact_url == deployment.resolved_artifact_url


def test_health_counts_live_workers_only(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    """Once: /health still counted a SIGKILLed worker 100 s later."""
    from fastapi.testclient import TestClient

    settings = make_settings(tmp_path, sqlite_url, redis_url)
    worker = start_worker(settings)
    try:
        with TestClient(create_app(settings, reaper=False)) as client:
            wait_until(lambda: client.get("/health").json()["workers"] == 1, timeout=60, what="the worker to count")
            os.kill(worker.pid, signal.SIGKILL)
            worker.wait(timeout=10)
            wait_until(lambda: client.get("/health").json()["workers"] == 0, timeout=40, interval=0.5,
                       what="the killed worker to stop counting")
    finally:
        stop_process(worker)


# ---------------------------------------------------------------------------- completeness and forks


def test_an_uncovered_checkpoint_is_not_resumed_from(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    """Once: a job resumed from a checkpoint past its stored rows and was 'finished' with rows missing."""
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    [job_id] = _submit(settings, episodes=3)
    first = start_worker(settings, "--burst")
    assert first.wait(timeout=150) == 0, stop_process(first)
    db = Database.from_url(sqlite_url)
    n = get_job(db, job_id).episodes_total
    assert n and get_job(db, job_id).status == "finished"
    # the rows of the later episodes vanish (as when a horse's writes were lost), the checkpoints stay
    with db.write() as s:
        for table in (Metric, Episode):
            s.execute(delete(table).where(table.job_id == job_id, table.phase != "pretrain"))
        s.execute(Job.__table__.update().where(Job.id == job_id).values(status="failed"))
    with db.write() as s:
        delivery = t.retry_job(s, job_id)
    JobQueue.from_settings(settings).enqueue([delivery])
    second = start_worker(settings, "--burst")
    assert second.wait(timeout=150) == 0, stop_process(second)
    job = get_job(db, job_id)
    assert job.status == "finished", job.error
    assert job.summary["resumed_from"] < n  # not from the last checkpoint: it is not covered
    assert_complete_once(db, job_id, n)


def test_no_database_handle_crosses_the_fork(tmp_path: Path, sqlite_url: str) -> None:
    """The worker parent's databases have no open handle at the moment it forks a horse."""
    from service.core import db as dbmod
    from workers.worker import guarded_fork, open_store_identity

    dbmod.dispose_all()  # the fixture's own migration engine: this process is now a fresh worker parent
    db_path = sqlite_url.removeprefix("sqlite:///")
    db, _ = open_store_identity(make_settings(tmp_path, sqlite_url, "redis://127.0.0.1:1/0"))
    busy = threading.Event()

    def reaper_like() -> None:  # the reaper thread reads while the main thread forks
        while not busy.is_set():
            with db.read() as s:
                s.execute(select(Job.id)).all()

    thread = threading.Thread(target=reaper_like, daemon=True)
    thread.start()
    inherited = []
    try:
        for _ in range(20):
            pid = guarded_fork()
            if pid == 0:
                count = 0
                for fd in os.listdir("/proc/self/fd"):
                    try:
                        count += os.readlink(f"/proc/self/fd/{fd}").startswith(db_path)
                    except OSError:
                        pass
                os._exit(min(count, 100))
            _, status = os.waitpid(pid, 0)
            inherited.append(os.waitstatus_to_exitcode(status))
    finally:
        busy.set()
        thread.join(timeout=10)
    assert inherited == [0] * 20


# ---------------------------------------------------------------------------- bad input


@pytest.fixture
def live_api(tmp_path: Path, sqlite_url: str, redis_url: str):  # type: ignore[no-untyped-def]
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    wait_until(lambda: srv.started, timeout=20, what="uvicorn")
    yield f"http://127.0.0.1:{port}"
    srv.should_exit = True
    thread.join(timeout=10)


NON_FINITE = [
    '{"name":"x","env":"cartpole","methods":[{"name":"casrl"}],"seeds":1,"episodes":NaN}',
    '{"name":"x","env":"cartpole","methods":["casrl"],"seeds":Infinity}',
    '{"name":"x","env":"cartpole","methods":["casrl"],"overrides":{"anp.lr":Infinity}}',
    '{"name":"x","env":"cartpole","methods":[{"name":"pets","overrides":{"planner.lam":-Infinity}}]}',
    '{"name":"x","env":"cartpole","methods":["casrl"],"resources":{"threads":NaN}}',
]


def test_non_finite_numbers_are_a_422_and_the_connection_survives(live_api: str) -> None:
    """Once: a 500 (the 422 handler could not render ``input: inf``) and a reset keep-alive connection."""
    with httpx.Client(base_url=live_api, timeout=30) as http:
        for body in NON_FINITE:
            r = http.post("/experiments", content=body, headers={"content-type": "application/json"})
            assert r.status_code == 422, (body, r.status_code, r.text[:300])
            assert json.loads(r.text)["message"]
            assert http.get("/health").status_code in (200, 503)  # the same connection still works


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"overrides": {"cem.population": 1_000_000, "planner.particles": 10_000}}, "overrides"),
        ({"overrides": {"planner.context_size": 100_000, "cem.population": 100_000}}, "overrides"),
        ({"methods": [{"name": "pets", "overrides": {"env.episode_steps": 10_000_000}}]}, "methods.0.overrides"),
        ({"episodes": True}, "episodes"),
        ({"seeds": True}, "seeds"),
    ],
)
def test_unbounded_sizes_are_refused(live_api: str, body: dict, field: str) -> None:
    """Once: ``cem.population: 10**12`` was accepted and the worker tried to allocate 32 TB."""
    spec = {"name": "big", "env": "cartpole", "methods": ["casrl"], **body}
    r = httpx.post(f"{live_api}/experiments", json=spec, timeout=60)
    assert r.status_code == 422, r.text[:300]
    assert r.json()["message"].startswith(field), r.json()["message"]


def test_a_queue_no_worker_serves_is_accepted_with_a_warning(live_api: str) -> None:
    """Once: ``device: cuda:99`` got a plain 201 and waited on the gpu queue forever, silently."""
    spec = {"name": "gpu", "env": "cartpole", "methods": ["casrl"], "resources": {"device": "cuda:99"}}
    r = httpx.post(f"{live_api}/experiments", json=spec, timeout=60)
    assert r.status_code == 201, r.text[:300]
    assert any("waiting for a cuda worker" in w for w in r.json()["warnings"]), r.json()["warnings"]
    cpu = httpx.post(f"{live_api}/experiments", json={**spec, "seeds": [5], "resources": {"device": "cpu"}}, timeout=60)
    assert any("waiting for a cpu worker" in w for w in cpu.json()["warnings"])  # no worker at all here
