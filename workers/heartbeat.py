"""The running job's pulse: a thread in the work-horse.

RQ's own liveness signals live in Redis and are judged only every few minutes; this
heartbeat lives in the job's database row, where the reapers look.  The
same thread carries control the other way: it notices a cancel request, or that the
execution was superseded (declared lost and re-enqueued), and raises the stop flag that
the run loop polls every control step.

A database outage does not stop the pulse.  The heartbeat keeps trying from memory (the
latest progress is written with the first beat that lands), logging when the outage
starts and when it ends, never once per poll; and a second thread (``Pulse``) keeps the
execution's pulse key alive in Redis, which is what the reaper consults before it calls
a job with a stale database heartbeat lost.  So a job is lost only when its horse is.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from redis import Redis

from service.core import jobs as transitions
from service.core.db import Database, describe
from service.core.presence import Beacon
from service.core.queue import pulse, unpulse
from workers import signals

log = logging.getLogger(__name__)


class StopFlag:
    """``should_stop`` for the library: two Event checks, cheap enough for every control step."""

    def __init__(self) -> None:
        self._event = threading.Event()
        self._reason: str | None = None

    def set(self, reason: str) -> None:
        if self._reason is None:
            self._reason = reason
        self._event.set()

    @property
    def reason(self) -> str | None:
        if self._reason is None and signals.preempted.is_set():
            return "preempted"
        return self._reason

    def __call__(self) -> bool:
        return self._event.is_set() or signals.preempted.is_set()


class Heartbeat(threading.Thread):
    def __init__(
        self, db: Database, job_id: str, attempt: int, stop: StopFlag, heartbeat_s: float, poll_s: float
    ) -> None:
        super().__init__(name=f"heartbeat-{job_id}", daemon=True)
        self.db = db
        self.job_id = job_id
        self.attempt = attempt
        self.stop_flag = stop
        self.heartbeat_s = heartbeat_s
        self.poll_s = min(poll_s, heartbeat_s)
        self._halt = threading.Event()
        self._progress: dict[str, Any] = {}
        self.beats = 0
        #: monotonic time the database stopped answering this thread; None while it answers
        self.outage_since: float | None = None

    def on_episode(self, record: dict[str, Any], done: int, total: int) -> None:
        """The library's per-episode callback: remembered here, written with the next beat."""
        self._progress = {
            "episodes_done": int(done),
            "episodes_total": int(total),
            "current_phase": record.get("phase"),
            "current_episode": int(record.get("episode", 0)),
        }

    def beat(self) -> None:
        with self.db.write() as session:
            result = transitions.heartbeat(session, self.job_id, self.attempt, dict(self._progress))
        self.beats += 1
        self._judge(result)

    def _judge(self, result: transitions.Beat) -> None:
        if not result.alive:
            self.stop_flag.set("superseded")
        elif result.cancel:
            self.stop_flag.set("cancel")

    def run(self) -> None:
        last = time.monotonic()
        while not self._halt.wait(self.poll_s):
            try:
                if time.monotonic() - last >= self.heartbeat_s:
                    self.beat()
                    last = time.monotonic()
                else:
                    with self.db.read() as session:
                        self._judge(transitions.peek(session, self.job_id, self.attempt))
            except Exception as exc:  # noqa: BLE001 - an outage: keep trying; the pulse keeps the job ours
                if self.outage_since is None:
                    self.outage_since = time.monotonic()
                    log.warning("heartbeat for %s: the database does not answer (%s); beating from memory "
                                "until it does, the pulse in Redis keeps this job", self.job_id, describe(exc))
                continue
            if self.outage_since is not None:
                log.warning("heartbeat for %s: the database answers again after %.1fs", self.job_id,
                            time.monotonic() - self.outage_since)
                self.outage_since = None

    def halt(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout=10)


class Pulse(Beacon):
    """The execution's pulse key in Redis, refreshed every ``heartbeat_s`` (``queue.pulse``).

    A thread of its own, so a database call that hangs in the heartbeat thread cannot
    let it expire.  Its TTL is the reaper's timeout: a horse that dies stops pulsing and
    its job is declared lost as soon as its database heartbeat is stale too.
    """

    def __init__(self, redis: Redis, namespace: str, job_id: str, attempt: int, heartbeat_s: float,
                 ttl_s: float) -> None:
        ttl = max(ttl_s, 3 * heartbeat_s)
        super().__init__(lambda: pulse(redis, namespace, job_id, attempt, ttl),
                         on_halt=lambda: unpulse(redis, namespace, job_id, attempt),
                         interval_s=heartbeat_s)
        self.name = f"pulse-{job_id}"
        self._failing = False

    def _try(self) -> None:
        """One warning per Redis outage, not one per beat."""
        from redis.exceptions import RedisError

        try:
            self.beat()
        except RedisError as exc:
            if not self._failing:
                log.warning("pulse: Redis unreachable (%s); the database heartbeat carries on alone", describe(exc))
            self._failing = True
            return
        if self._failing:
            log.warning("pulse: Redis answers again")
        self._failing = False
