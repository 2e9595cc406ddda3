"""Real forking workers (``casrl worker`` subprocesses) running real casrl smoke jobs.

Covers completion, a SIGKILLed worker whose job another worker finishes from its
checkpoint (every metric row exactly once), SIGTERM preemption, cancel, and failure.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from sqlalchemy import func, select

from service.core.queue import JobQueue
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.core import jobs as t
from service.core import queries
from service.core.db import Database
from service.core.events import events_after
from service.core.models import Episode, Job, Metric
from casrl.source import source_fingerprint
from svc_helpers import (ROOT, TINY, make_settings, read_log, settings_env, spawn_logged, start_worker, stop_process,
                         wait_until)

pytestmark = pytest.mark.timeout(180)


def submit(settings: Settings, seeds: int = 1, episodes: int = 2, **overrides: object) -> list[str]:
    spec = ExperimentSpec.model_validate(
        {"name": "w", "env": "cartpole", "methods": ["casrl"], "seeds": seeds, "episodes": episodes,
         "overrides": {**TINY, **overrides}, "resources": {"threads": 1}}
    )
    db = Database.from_url(settings.resolved_database_url)
    with db.write() as s:
        created = create_experiment(s, spec, settings)
    JobQueue.from_settings(settings).enqueue(created.deliveries)
    return [d.job_id for d in created.deliveries]


def expected_episodes(episodes: int, **overrides: object) -> int:
    from casrl import RunSpec
    from casrl.run import build_schedule, resolve_config

    spec = RunSpec(env="cartpole", method="casrl", episodes=episodes, overrides={**TINY, **overrides})
    return len(build_schedule(resolve_config(spec), "cartpole", 0, True))


def job(settings: Settings, job_id: str) -> Job:
    with Database.from_url(settings.resolved_database_url).read() as s:
        return queries.get_job(s, job_id)


def assert_metrics_exactly_once(settings: Settings, job_id: str, n_episodes: int) -> None:
    with Database.from_url(settings.resolved_database_url).read() as s:
        rows = s.execute(select(Metric.phase, Metric.episode, Metric.cell, Metric.name).where(Metric.job_id == job_id)).all()
        episodes = s.execute(select(Episode.phase, Episode.episode, Episode.cell).where(Episode.job_id == job_id)).all()
    counts = Counter(rows)
    assert counts and max(counts.values()) == 1  # nothing duplicated
    assert len(set(episodes)) == len(episodes) == n_episodes  # nothing lost
    per_episode = Counter((p, e, c) for p, e, c, _ in rows)
    assert set(per_episode) == set(episodes)
    from casrl.sinks import METRIC_NAMES

    for key, n in per_episode.items():
        names = {name for p, e, c, name in rows if (p, e, c) == key}
        assert set(METRIC_NAMES) <= names, key


@pytest.fixture
def wsettings(tmp_path: Path, sqlite_url: str, redis_url: str) -> Settings:
    return make_settings(tmp_path, sqlite_url, redis_url)


def test_burst_worker_runs_real_jobs(wsettings: Settings) -> None:
    job_ids = submit(wsettings, seeds=2)
    worker = start_worker(wsettings, "--burst")
    assert worker.wait(timeout=150) == 0, stop_process(worker)
    n = expected_episodes(2)
    for job_id in job_ids:
        j = job(wsettings, job_id)
        assert j.status == "finished", (j.error, j.traceback)
        assert j.attempt == 1 and j.episodes_done == j.episodes_total == n
        assert j.summary["episodes"] == n and j.summary["resumed_from"] == 0
        assert_metrics_exactly_once(wsettings, job_id, n)
    ckpts = list((Path(wsettings.resolved_artifact_url) / "jobs" / job_ids[0] / "checkpoints").iterdir())
    assert [p.name for p in ckpts if p.name.startswith("ckpt-")] != []
    with Database.from_url(wsettings.resolved_database_url).read() as s:
        exp_id = job(wsettings, job_ids[0]).experiment_id
        kinds = Counter(e.kind for e in events_after(s, exp_id, limit=1000))
    assert kinds["metrics"] == 2 * n and kinds["job.status"] == 4  # running + finished per job


def test_an_edit_to_the_library_after_the_worker_started_does_not_reach_its_jobs(wsettings: Settings, tmp_path: Path) -> None:
    """A study's workers run the code they started with: an edit to the source tree mid-study (here, a
    method module that now fails on import, which a horse used to import for itself when its job reached
    it) changes nothing a job runs, and the job's summary names the source it ran."""
    src = tmp_path / "src"  # a source tree of its own, run from its root as a study's checkout would be
    for package in ("casrl", "service", "workers"):
        shutil.copytree(ROOT / package, src / package, ignore=shutil.ignore_patterns("__pycache__"))
    started_with = source_fingerprint(src / "casrl")
    env = settings_env(wsettings, PYTHONPATH=os.pathsep.join([str(src), str(Path(__file__).resolve().parent)]))
    worker = spawn_logged([sys.executable, "-m", "service.cli", "worker"], env, cwd=src, start_new_session=True)
    try:
        wait_until(lambda: "casrl worker" in read_log(worker) or worker.poll() is not None, timeout=90, what="worker start")
        assert worker.poll() is None, read_log(worker)
        with open(src / "casrl" / "methods" / "casrl.py", "a") as f:
            f.write("\nraise RuntimeError('edited after the worker started')\n")
        assert source_fingerprint(src / "casrl") != started_with
        (job_id,) = submit(wsettings)
        wait_until(lambda: job(wsettings, job_id).status in ("finished", "failed"), timeout=150, what="the job")
        j = job(wsettings, job_id)
        assert j.status == "finished", (j.error, read_log(worker))
        assert j.summary["library_source"] == started_with
    finally:
        stop_process(worker)


def test_export_follow_keeps_the_folder_current_until_the_study_ends(wsettings: Settings, tmp_path: Path) -> None:
    """``casrl export --follow`` exports a running study again and again, runs ``--exec`` once for each rise in
    the finished count (so each finished job can be committed the moment it lands), and stops by itself
    when no job is queued or running: a machine lost mid-study then loses only unfinished jobs."""
    job_ids = submit(wsettings, seeds=2)
    exp_id = job(wsettings, job_ids[0]).experiment_id
    out, log = tmp_path / "export", tmp_path / "finished.log"
    follower = spawn_logged(
        [sys.executable, "-m", "service.cli", "export", exp_id, "--out", str(out), "--follow", "--every", "0.3",
         "--exec", f'echo "$CASRL_EXPORT_FINISHED" >> {log}'],
        settings_env(wsettings), cwd=ROOT,
    )
    try:
        wait_until(lambda: (out / "experiment.json").exists() or follower.poll() is not None, timeout=60, what="the first export")
        assert follower.poll() is None, read_log(follower)  # both jobs are queued: it follows
        assert not log.exists()  # nothing finished yet, so nothing was run
        worker = start_worker(wsettings, "--burst")
        assert worker.wait(timeout=150) == 0, stop_process(worker)
        assert follower.wait(timeout=60) == 0, read_log(follower)  # the study ended: so does the follower
    finally:
        stop_process(follower)
    manifest = json.loads((out / "experiment.json").read_text())
    assert manifest["counts"]["by_status"] == {"finished": 2}
    counts = [int(line) for line in log.read_text().split()]
    assert counts == sorted(set(counts)) and counts[-1] == 2  # once per rise, the last one with both jobs in


def test_export_exec_needs_follow(wsettings: Settings, tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "service.cli", "export", "exp_x", "--out", str(tmp_path / "e"),
                           "--exec", "true"], env=settings_env(wsettings), cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2 and "--follow" in done.stdout + done.stderr


@pytest.mark.slow
@pytest.mark.parametrize("db", ["sqlite", "postgresql"])
def test_sigkilled_worker_is_resumed_by_another(db: str, tmp_path: Path, redis_url: str, request: pytest.FixtureRequest) -> None:
    if db == "sqlite":
        url = request.getfixturevalue("sqlite_url")
    else:
        from conftest import _truncate

        url = request.getfixturevalue("pg_url")
        _truncate(Database.from_url(url))
    settings = make_settings(tmp_path, url, redis_url)
    overrides = {"env.episode_steps": 25}
    [job_id] = submit(settings, episodes=10, **overrides)
    n = expected_episodes(10, **overrides)
    first = start_worker(settings, "--no-reaper")
    try:
        wait_until(lambda: job(settings, job_id).episodes_done >= 3, timeout=180, what="a few episodes")
        j = job(settings, job_id)
        assert j.status == "running" and j.episodes_done < n
        horse = int(j.worker_pid)
        # the machine is gone: the worker and its work-horse die together, no clean-up at all
        os.kill(first.pid, signal.SIGKILL)
        os.kill(horse, signal.SIGKILL)
        first.wait(timeout=10)
    finally:
        stop_process(first)
    second = start_worker(settings)
    try:
        j = wait_until(lambda: (x := job(settings, job_id)).status in ("finished", "failed") and x, timeout=120,
                       what="the job to finish on the second worker")
    finally:
        log = stop_process(second)
    assert j.status == "finished", (j.error, log[-3000:])
    assert j.attempt == 2 and j.lost_count == 1
    # resumed from its checkpoint, not from scratch; episodes_done counts stored rows, which are written just
    # before each checkpoint, so the checkpoint may trail them by the episode in flight
    assert j.summary["resumed_from"] >= 2
    assert_metrics_exactly_once(settings, job_id, n)


def test_sigterm_checkpoints_and_requeues(wsettings: Settings) -> None:
    overrides = {"env.episode_steps": 25}
    [job_id] = submit(wsettings, episodes=10, **overrides)
    first = start_worker(wsettings, "--no-reaper")
    try:
        wait_until(lambda: job(wsettings, job_id).episodes_done >= 2, timeout=90, what="two episodes")
        first.send_signal(signal.SIGTERM)
        assert first.wait(timeout=60) == 0
    finally:
        stop_process(first)
    j = job(wsettings, job_id)
    assert j.status == "queued" and j.attempt == 2 and j.lost_count == 0, (j.status, j.error)
    second = start_worker(wsettings, "--burst")
    assert second.wait(timeout=120) == 0, stop_process(second)
    j = job(wsettings, job_id)
    assert j.status == "finished" and j.summary["resumed_from"] >= 2
    assert_metrics_exactly_once(wsettings, job_id, expected_episodes(10, **overrides))


def test_sigterm_stops_an_idle_worker_at_once(wsettings: Settings) -> None:
    """An idle worker's stop is not a lost Redis: it exits instead of starting a new incarnation."""
    from redis import Redis

    name = f"idle-stop-{os.getpid()}"
    worker = start_worker(wsettings, "--no-reaper", "--name", name)
    redis = Redis.from_url(wsettings.redis_url)
    try:
        # RQ marks a worker idle only inside its loop, after it installed its signal handlers
        wait_until(lambda: redis.hget(f"rq:worker:{name}", "state") == b"idle", timeout=60, what="the worker's loop")
        worker.send_signal(signal.SIGTERM)
        assert worker.wait(timeout=20) == 0
    finally:
        log = stop_process(worker)
    assert "resuming" not in log, log


def test_cancel_stops_a_running_job_and_keeps_what_it_wrote(wsettings: Settings) -> None:
    [job_id] = submit(wsettings, episodes=30, **{"env.episode_steps": 25})
    worker = start_worker(wsettings, "--burst")
    try:
        wait_until(lambda: job(wsettings, job_id).episodes_done >= 2, timeout=90, what="two episodes")
        with Database.from_url(wsettings.resolved_database_url).write() as s:
            t.cancel_job(s, job_id)
        j = wait_until(lambda: (x := job(wsettings, job_id)).status != "running" and x, timeout=30, what="cancel")
        assert worker.wait(timeout=60) == 0
    finally:
        stop_process(worker)
    assert j.status == "cancelled"
    with Database.from_url(wsettings.resolved_database_url).read() as s:
        kept = s.scalar(select(func.count()).select_from(Episode).where(Episode.job_id == job_id))
    assert 2 <= kept < expected_episodes(30, **{"env.episode_steps": 25})


def test_an_exception_fails_the_job_with_its_traceback(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    settings = make_settings(tmp_path, sqlite_url, redis_url, runner="svc_runners:nan_run")
    [job_id] = submit(settings)
    worker = start_worker(settings, "--burst")
    assert worker.wait(timeout=120) == 0, stop_process(worker)
    j = job(settings, job_id)
    assert j.status == "failed" and j.error.startswith("FloatingPointError: non-finite loss")
    assert "nan_run" in j.traceback and j.finished_at is not None
    with Database.from_url(settings.resolved_database_url).read() as s:
        assert queries.metric_count(s, job_id) == 1  # what it wrote before failing is kept
