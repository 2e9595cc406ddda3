"""The Redis side: job ids in RQ queues, nothing else.

Redis is a delivery mechanism.  Each RQ job carries only ``(job_id, attempt)``; the
database row says what to run.  If Redis loses a job (flushed, restarted without
persistence) the reaper re-enqueues it from the database.

Priority is three physical queues per logical queue (``cpu-high``, ``cpu``,
``cpu-low``); a worker lists them in that order and RQ always drains the first
non-empty one, so priority is strict and needs no scheduler.

Each execution gets its own RQ id (``<job>-a<attempt>``), so a re-enqueued job never
collides with the stale entry a dead worker left in RQ's registries.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from redis import Redis
from rq import Queue, Worker
from rq.job import Job as RQJob
from rq.job import JobStatus
from rq.serializers import JSONSerializer

from service.settings import Settings

JOB_FUNC = "workers.job.run_job"
PRIORITIES = ("high", "normal", "low")
_ALIVE = {JobStatus.QUEUED, JobStatus.STARTED, JobStatus.DEFERRED, JobStatus.SCHEDULED}


def physical_queue(logical: str, priority: str) -> str:
    return logical if priority == "normal" else f"{logical}-{priority}"


def worker_queues(logicals: Sequence[str]) -> list[str]:
    """The physical queues a worker listens on, highest priority first."""
    out: list[str] = []
    for logical in logicals:
        out += [physical_queue(logical, p) for p in PRIORITIES]
    return out


def rq_job_id(job_id: str, attempt: int) -> str:
    return f"{job_id}-a{attempt}"


def connect(url: str, timeout: float | None = 5.0, socket_timeout: float | None = None) -> Redis:
    """``socket_timeout`` stays None for workers: RQ blocks on BLPOP for minutes."""
    return Redis.from_url(
        url, socket_connect_timeout=timeout, socket_timeout=socket_timeout, health_check_interval=30
    )


@dataclass(frozen=True)
class Delivery:
    """One execution to put on a queue."""

    job_id: str
    attempt: int
    queue: str
    timeout_s: int


class JobQueue:
    def __init__(self, redis: Redis, settings: Settings) -> None:
        self.redis = redis
        self.settings = settings
        self._queues: dict[str, Queue] = {}

    @classmethod
    def from_settings(cls, settings: Settings) -> JobQueue:
        return cls(connect(settings.redis_url, socket_timeout=10.0), settings)

    def queue(self, name: str) -> Queue:
        q = self._queues.get(name)
        if q is None:
            q = Queue(name, connection=self.redis, serializer=JSONSerializer)
            self._queues[name] = q
        return q

    def enqueue(self, deliveries: Iterable[Delivery]) -> int:
        """Enqueues executions in one pipeline per queue; returns how many."""
        by_queue: dict[str, list[Delivery]] = {}
        for d in deliveries:
            by_queue.setdefault(d.queue, []).append(d)
        n = 0
        for name, items in by_queue.items():
            q = self.queue(name)
            datas = [
                Queue.prepare_data(
                    JOB_FUNC,
                    args=(d.job_id, d.attempt),
                    job_id=rq_job_id(d.job_id, d.attempt),
                    timeout=d.timeout_s,
                    result_ttl=self.settings.result_ttl_s,
                    failure_ttl=max(self.settings.result_ttl_s, 24 * 3600),
                    description=f"casrl job {d.job_id} attempt {d.attempt}",
                )
                for d in items
            ]
            for start in range(0, len(datas), 1000):
                q.enqueue_many(datas[start : start + 1000])
            n += len(items)
        return n

    def drop(self, executions: Iterable[tuple[str, int]]) -> None:
        """Deletes queued RQ job hashes so workers skip them without forking.

        The id stays in the queue list (removing it is O(queue length) each); RQ
        discards ids whose hash is gone when it dequeues them.
        """
        pipe = self.redis.pipeline(transaction=False)
        for job_id, attempt in executions:
            pipe.delete(RQJob.key_for(rq_job_id(job_id, attempt)))
        pipe.execute()

    def alive(self, executions: Sequence[tuple[str, int]]) -> list[bool]:
        """Whether each execution is still somewhere RQ will run it (or is running it)."""
        if not executions:
            return []
        pipe = self.redis.pipeline(transaction=False)
        for job_id, attempt in executions:
            pipe.hget(RQJob.key_for(rq_job_id(job_id, attempt)), "status")
        out = []
        for status in pipe.execute():
            out.append(status is not None and status.decode() in {s.value for s in _ALIVE})
        return out

    def worker_count(self) -> int:
        return Worker.count(connection=self.redis)

    def ping(self) -> bool:
        return bool(self.redis.ping())
