"""The reaper, in-process against real Redis and both databases."""

from __future__ import annotations

from datetime import timedelta

from rq import Queue
from rq.serializers import JSONSerializer
from sqlalchemy import update

from service.core.queue import JobQueue, connect
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.core import jobs as t
from service.core import queries
from service.core.db import Database
from service.core.models import Job
from service.core.types import utcnow
from svc_helpers import rq_queue
from service.core.reaper import ReaperThread, reap_once


def setup(database: Database, settings: Settings, seeds: int = 2) -> list[str]:
    spec = ExperimentSpec.model_validate({"env": "cartpole", "methods": ["casrl"], "seeds": seeds})
    with database.write() as s:
        created = create_experiment(s, spec, settings)
    JobQueue.from_settings(settings).enqueue(created.deliveries)
    return [d.job_id for d in created.deliveries]


def age(database: Database, job_id: str, seconds: float, column: str = "heartbeat_at") -> None:
    with database.write() as s:
        s.execute(update(Job).where(Job.id == job_id).values({column: utcnow() - timedelta(seconds=seconds)}))


def test_a_silent_running_job_is_requeued_once(database: Database, settings: Settings) -> None:
    a, b = setup(database, settings)
    with database.write() as s:
        t.claim(s, a, 1, "dead-worker")
        t.claim(s, b, 1, "live-worker")
    age(database, a, settings.reaper_timeout_s + 1)
    queue = JobQueue.from_settings(settings)
    sweep = reap_once(database, queue, settings)
    assert sweep.lost == [a] and sweep.enqueued == 1
    assert reap_once(database, queue, settings).lost == []  # a second reaper finds nothing to do
    with database.read() as s:
        ja, jb = queries.get_job(s, a), queries.get_job(s, b)
    assert (ja.status, ja.attempt, ja.lost_count, ja.worker) == ("queued", 2, 1, None)
    assert (jb.status, jb.attempt) == ("running", 1)
    q = rq_queue(settings)
    assert f"{a}-a2" in q.job_ids


def test_recovered_work_resumes_before_jobs_not_yet_started(database: Database, settings: Settings) -> None:
    """A lost job goes to the head of its queue, so a study finishes its jobs in submission order."""
    a, b, c = setup(database, settings, seeds=3)  # queued a, b, c
    with database.write() as s:
        t.claim(s, a, 1, "dead-worker")
    q = rq_queue(settings)
    q.remove(f"{a}-a1")  # the dead worker had dequeued it
    assert q.job_ids == [f"{b}-a1", f"{c}-a1"]
    age(database, a, settings.reaper_timeout_s + 1)
    assert reap_once(database, JobQueue.from_settings(settings), settings).lost == [a]
    assert q.job_ids == [f"{a}-a2", f"{b}-a1", f"{c}-a1"]


def test_several_redelivered_jobs_keep_their_order_at_the_front(database: Database, settings: Settings) -> None:
    a, b, c = setup(database, settings, seeds=3)
    connect(settings.redis_url).flushdb()  # Redis restarted without persistence
    [new] = setup(database, settings, seeds=1)  # a later submission, enqueued on the fresh Redis
    for job_id, seconds in ((a, 30), (b, 20), (c, 10)):
        age(database, job_id, settings.reaper_timeout_s + seconds, "enqueued_at")
    assert reap_once(database, JobQueue.from_settings(settings), settings).redelivered == [a, b, c]
    assert rq_queue(settings).job_ids == [f"{a}-a2", f"{b}-a2", f"{c}-a2", f"{new}-a1"]


def test_jobs_lost_by_redis_are_redelivered_from_the_database(database: Database, settings: Settings) -> None:
    a, b = setup(database, settings)
    connect(settings.redis_url).flushdb()  # Redis restarted without persistence
    age(database, a, settings.reaper_timeout_s + 1, "enqueued_at")
    sweep = reap_once(database, JobQueue.from_settings(settings), settings)
    assert sweep.redelivered == [a]  # b was enqueued too recently to judge
    q = rq_queue(settings)
    assert q.job_ids == [f"{a}-a2"]
    with database.read() as s:
        assert queries.get_job(s, a).attempt == 2 and queries.get_job(s, a).status == "queued"


def test_reaper_thread_sweeps_periodically(database: Database, settings: Settings) -> None:
    [a] = setup(database, settings, seeds=1)
    with database.write() as s:
        t.claim(s, a, 1, "w")
    age(database, a, settings.reaper_timeout_s + 1)
    thread = ReaperThread(settings)
    thread.start()
    try:
        import time

        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            with database.read() as s:
                if queries.get_job(s, a).status == "queued":
                    break
            time.sleep(0.1)
    finally:
        thread.halt()
    with database.read() as s:
        assert queries.get_job(s, a).attempt == 2
