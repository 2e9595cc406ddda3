"""Failure detection the service owns (RQ's takes 92 s to 13 min and does not retry).

One sweep:

1. a running job whose heartbeat is older than ``reaper_timeout_s`` and whose horse no
   longer pulses in Redis is lost: it goes back to queued with the next attempt (or
   fails after ``max_attempts`` losses) and a new execution is enqueued; the next worker
   resumes it from its last checkpoint.  A stale heartbeat alone proves nothing: during
   a database outage no horse can write one, and the first sweep after the database
   comes back would otherwise take every running job from its live horse.  "Lost"
   means the horse is gone: its pulse (``queue.pulse``) expired with it.  When Redis
   cannot say, nothing is declared lost in that sweep;
2. a queued job whose RQ entry is gone (Redis flushed or restarted, an enqueue that
   never reached it) is delivered again: Redis is never the only copy of anything.

Every worker runs a reaper thread, and so does the API: sweeps are conditional
UPDATEs, so concurrent reapers never double-enqueue.  Detection takes at most
``reaper_timeout_s + reaper_interval_s`` (30 + 10 s by default).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field

from redis.exceptions import RedisError

from service.core import jobs as transitions
from service.core.db import Database, describe
from service.core.queue import Delivery, JobQueue
from service.core.settings import Settings

log = logging.getLogger(__name__)


@dataclass
class Sweep:
    lost: list[str] = field(default_factory=list)
    redelivered: list[str] = field(default_factory=list)
    enqueued: int = 0


def reap_once(db: Database, queue: JobQueue, settings: Settings) -> Sweep:
    sweep = Sweep()
    deliveries: list[Delivery] = []
    with db.read() as session:
        stale = transitions.stale_running(session, settings.reaper_timeout_s)
    if stale:
        try:
            pulsing = queue.pulsing(stale)
        except RedisError:
            log.warning("reaper: Redis cannot say whether %d job(s) with a stale heartbeat still run; "
                        "declaring none lost this sweep", len(stale))
            pulsing = [True] * len(stale)
        alive = [job_id for (job_id, _), p in zip(stale, pulsing) if p]
        if alive:
            log.info("reaper: %s have a stale heartbeat but their horses pulse: not lost (database outage?)", alive)
        stale = [s for s, p in zip(stale, pulsing) if not p]
    for job_id, attempt in stale:
        with db.write() as session:
            delivery = transitions.requeue(
                session, job_id, attempt, reason=f"no heartbeat for {settings.reaper_timeout_s:g}s", lost=True
            )
        sweep.lost.append(job_id)
        if delivery is not None:
            deliveries.append(delivery)
    with db.read() as session:
        waiting = transitions.old_queued(session, settings.reaper_timeout_s)
    if waiting:
        for (job_id, attempt), alive in zip(waiting, queue.alive(waiting)):
            if alive:
                continue
            with db.write() as session:
                delivery = transitions.redeliver(session, job_id, attempt)
            if delivery is not None:
                sweep.redelivered.append(job_id)
                deliveries.append(delivery)
    if deliveries:
        sweep.enqueued = queue.enqueue(deliveries)
    if sweep.lost or sweep.redelivered:
        log.warning("reaper: lost %s, redelivered %s", sweep.lost, sweep.redelivered)
    return sweep


class ReaperThread(threading.Thread):
    """Sweeps every ``reaper_interval_s`` until stopped; errors are logged, never fatal."""

    def __init__(self, settings: Settings, db: Database | None = None, queue: JobQueue | None = None) -> None:
        super().__init__(name="casrl-reaper", daemon=True)
        self.settings = settings
        self.db = db
        self.queue = queue
        self._halt = threading.Event()
        self.sweeps = 0

    def run(self) -> None:
        db = self.db or Database.from_url(self.settings.resolved_database_url)
        queue = self.queue or JobQueue.from_settings(self.settings)
        failing_since: float | None = None
        while not self._halt.wait(self.settings.reaper_interval_s):
            try:
                reap_once(db, queue, self.settings)
                self.sweeps += 1
            except Exception as exc:  # noqa: BLE001 - a DB or Redis outage: try again next interval
                if failing_since is None:  # once per outage, not once per interval
                    failing_since = time.monotonic()
                    log.warning("reaper sweep failed (%s); retrying every %gs", describe(exc),
                                self.settings.reaper_interval_s, exc_info=True)
                continue
            if failing_since is not None:
                log.warning("reaper sweeps again after %.1fs", time.monotonic() - failing_since)
                failing_since = None

    def halt(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout=10)
