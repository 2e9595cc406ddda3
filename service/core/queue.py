"""The Redis side: job ids in RQ queues, nothing else.

Redis is a delivery mechanism.  Each RQ job carries only ``(job_id, attempt)``; the
database row says what to run.  If Redis loses a job (flushed, restarted without
persistence) the reaper re-enqueues it from the database.

Priority is three physical queues per logical queue (``cpu-high``, ``cpu``,
``cpu-low``); a worker lists them in that order and RQ always drains the first
non-empty one, so priority is strict and needs no scheduler.

Each execution gets its own RQ id (``<job>-a<attempt>``), so a re-enqueued job never
collides with the stale entry a dead worker left in RQ's registries.

Queue names and this module's own keys carry the store's namespace
(``service.core.identity``): ``casrl-<id>:cpu``.  Two deployments can share a Redis.

A running horse also keeps a pulse key (``<namespace>:pulse:<job_id>``, the attempt,
expiring after ``reaper_timeout_s``): the reaper's proof that an execution whose database
heartbeat is stale is really gone, and not merely cut off from its database.

Connections retry with exponential backoff (redis-py's ``Retry``), so a Redis restart
is a pause, not a crash.  Workers announce themselves with a key that expires
(``<namespace>:worker:<name>``); ``/health`` counts those, so a SIGKILLed worker stops
counting within ``PRESENCE_TTL_S``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

from redis import Redis
from redis.backoff import ExponentialWithJitterBackoff
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from redis.retry import Retry
from rq import Queue, Worker
from rq.job import Job as RQJob
from rq.job import JobStatus
from rq.serializers import JSONSerializer

from service.core.settings import Settings

JOB_FUNC = "workers.job.run_job"
PRIORITIES = ("high", "normal", "low")
_ALIVE = {JobStatus.QUEUED, JobStatus.STARTED, JobStatus.DEFERRED, JobStatus.SCHEDULED}


#: remove an id from a queue list and push it on the head, atomically; returns how many were removed
_PROMOTE = """
local n = redis.call('LREM', KEYS[1], 0, ARGV[1])
if n > 0 then redis.call('LPUSH', KEYS[1], ARGV[1]) end
return n
"""


def physical_queue(logical: str, priority: str) -> str:
    return logical if priority == "normal" else f"{logical}-{priority}"


def logical_queue(physical: str) -> str:
    """``cpu-high`` -> ``cpu``: the queue a worker is started with."""
    for p in PRIORITIES:
        if p != "normal" and physical.endswith(f"-{p}"):
            return physical[: -len(p) - 1]
    return physical


def waiting_for(logical: str, device: str) -> str:
    """What a queued job that no live worker serves waits for: ``waiting for a cuda worker``."""
    return f"waiting for a {'cuda' if device.startswith('cuda') else logical} worker"


def worker_queues(logicals: Sequence[str]) -> list[str]:
    """The physical queues a worker listens on, highest priority first."""
    out: list[str] = []
    for logical in logicals:
        out += [physical_queue(logical, p) for p in PRIORITIES]
    return out


def rq_job_id(job_id: str, attempt: int) -> str:
    return f"{job_id}-a{attempt}"


#: how long a worker's presence key lives without a refresh; refreshed every third of it
PRESENCE_TTL_S = 15


def backoff() -> ExponentialWithJitterBackoff:
    """The one reconnect schedule: 0.25 s doubling to 10 s, with jitter."""
    return ExponentialWithJitterBackoff(base=0.25, cap=10.0)


def connect(url: str, timeout: float | None = 5.0, socket_timeout: float | None = None, retries: int = 1) -> Redis:
    """``socket_timeout`` stays None for workers: RQ blocks on BLPOP for minutes.

    ``retries``: each command is retried this many times on a connection error or a
    timeout, with ``backoff()`` between tries.  The API keeps it low (a request should
    fail fast, the reaper redelivers); workers ride out a restart with 8 (about 40 s).
    """
    return Redis.from_url(
        url,
        socket_connect_timeout=timeout,
        socket_timeout=socket_timeout,
        health_check_interval=30,
        retry=Retry(backoff(), retries),
        retry_on_error=[RedisConnectionError, RedisTimeoutError],
    )


def namespaced(namespace: str | None, name: str) -> str:
    return f"{namespace}:{name}" if namespace else name


@dataclass(frozen=True)
class Delivery:
    """One execution to put on a queue."""

    job_id: str
    attempt: int
    queue: str
    timeout_s: int
    #: recovered work (a lost or released job, a vanished queue entry) resumes before jobs not yet
    #: started, so an interrupted study keeps finishing its jobs in submission (seed-major) order
    at_front: bool = False


class JobQueue:
    """The queues of one store (``namespace``) on one Redis."""

    def __init__(self, redis: Redis, settings: Settings, namespace: str | None = None) -> None:
        self.redis = redis
        self.settings = settings
        self.namespace = namespace
        self._queues: dict[str, Queue] = {}
        self._promote = redis.register_script(_PROMOTE)  # EVALSHA; redis-py loads it on the first call

    @classmethod
    def from_settings(cls, settings: Settings, namespace: str | None = None) -> JobQueue:
        """``namespace`` defaults to the identity of the database ``settings`` name."""
        if namespace is None:
            from service.core.db import Database
            from service.core.identity import load_identity

            namespace = load_identity(Database.from_url(settings.resolved_database_url)).namespace
        return cls(connect(settings.redis_url, socket_timeout=10.0), settings, namespace)

    def queue(self, name: str) -> Queue:
        """The RQ queue for the physical queue ``name`` (``cpu-high``) of this store."""
        q = self._queues.get(name)
        if q is None:
            q = Queue(namespaced(self.namespace, name), connection=self.redis, serializer=JSONSerializer)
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
            # front entries are pushed one by one onto the head: reversed, they keep their given order
            ordered = [d for d in reversed(items) if d.at_front] + [d for d in items if not d.at_front]
            datas = [
                Queue.prepare_data(
                    JOB_FUNC,
                    args=(d.job_id, d.attempt),
                    job_id=rq_job_id(d.job_id, d.attempt),
                    timeout=d.timeout_s,
                    result_ttl=self.settings.result_ttl_s,
                    failure_ttl=max(self.settings.result_ttl_s, 24 * 3600),
                    description=f"casrl job {d.job_id} attempt {d.attempt}",
                    at_front=d.at_front,
                )
                for d in ordered
            ]
            for start in range(0, len(datas), 1000):
                q.enqueue_many(datas[start : start + 1000])
            n += len(items)
        return n

    def promote(self, job_id: str, attempt: int, queue: str) -> bool:
        """Moves a waiting execution to the head of its queue, so the next free worker runs it.

        One Lua call (remove, then push on the head), so a worker never sees it twice or
        not at all.  False when the id is not in the list: a worker has just taken it, or
        Redis lost it (the reaper re-enqueues it).
        """
        return bool(self._promote(keys=[self.queue(queue).key], args=[rq_job_id(job_id, attempt)]))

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

    def pulsing(self, executions: Sequence[tuple[str, int]]) -> list[bool]:
        """Whether each execution's horse pulsed within its TTL (raises ``RedisError`` when Redis cannot say)."""
        if not executions:
            return []
        values = self.redis.mget([pulse_key(self.namespace, job_id) for job_id, _ in executions])
        return [v is not None and v == str(int(attempt)).encode() for v, (_, attempt) in zip(values, executions)]

    def worker_count(self) -> int:
        """Live workers of this store, judged by their presence keys (not RQ's registry)."""
        return len(self.live_workers())

    def live_workers(self) -> list[dict[str, Any]]:
        """What each live worker of this store announced (name, host, pid, queues, ...)."""
        keys = list(self.redis.scan_iter(match=presence_key(self.namespace, "*"), count=500))
        if not keys:
            return []
        out = []
        for raw in self.redis.mget(keys):
            if raw:
                try:
                    out.append(json.loads(raw))
                except ValueError:
                    continue
        return out

    def served_queues(self) -> set[str]:
        """The logical queues some live worker of this store listens on."""
        return {q for w in self.live_workers() for q in w.get("queues", [])}

    def ping(self) -> bool:
        return bool(self.redis.ping())


def pulse_key(namespace: str | None, job_id: str) -> str:
    return namespaced(namespace, f"pulse:{job_id}")


def pulse(redis: Redis, namespace: str | None, job_id: str, attempt: int, ttl_s: float) -> None:
    """The running execution says it is alive, in Redis, whatever state its database is in.

    The reaper declares a job lost only when its database heartbeat is stale *and* this
    key is gone (or names another attempt): a horse that is alive while only its
    database is down keeps its job.
    """
    redis.set(pulse_key(namespace, job_id), str(int(attempt)), px=max(1, int(ttl_s * 1000)))


def unpulse(redis: Redis, namespace: str | None, job_id: str, attempt: int) -> None:
    """Removes the pulse of this execution (not of a newer one) when the horse is done with the job."""
    key = pulse_key(namespace, job_id)
    if redis.get(key) == str(int(attempt)).encode():
        redis.delete(key)


def presence_key(namespace: str | None, worker_name: str) -> str:
    return namespaced(namespace, f"worker:{worker_name}")


def announce(redis: Redis, namespace: str | None, worker_name: str, info: dict[str, Any]) -> None:
    """Sets (or refreshes) a worker's presence key; it expires after ``PRESENCE_TTL_S``."""
    redis.set(presence_key(namespace, worker_name), json.dumps(info), ex=PRESENCE_TTL_S)


def withdraw(redis: Redis, namespace: str | None, worker_name: str) -> None:
    redis.delete(presence_key(namespace, worker_name))


DEPLOYMENT_TTL_S = 120


def register_deployment(redis: Redis, namespace: str, info: dict[str, Any]) -> None:
    """Announces that a deployment (a store) uses this Redis; refreshed by its processes."""
    redis.set(f"casrl:deployment:{namespace}", json.dumps(info), ex=DEPLOYMENT_TTL_S)


def deployments(redis: Redis) -> dict[str, dict[str, Any]]:
    """Every deployment announced on this Redis in the last ``DEPLOYMENT_TTL_S``."""
    out: dict[str, dict[str, Any]] = {}
    for key in redis.scan_iter(match="casrl:deployment:*", count=500):
        raw = redis.get(key)
        if raw:
            name = key.decode().split(":", 2)[2] if isinstance(key, bytes) else str(key).split(":", 2)[2]
            try:
                out[name] = json.loads(raw)
            except ValueError:
                out[name] = {}
    return out
