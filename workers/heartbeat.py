"""The running job's pulse: a thread in the work-horse.

RQ's own liveness signals live in Redis and are judged only every few minutes; this
heartbeat lives in the job's database row, where the reapers look.  The
same thread carries control the other way: it notices a cancel request, or that the
execution was superseded (declared lost and re-enqueued), and raises the stop flag that
the run loop polls every control step.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

from service.core import jobs as transitions
from service.core.db import Database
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
            except Exception:  # a database hiccup: keep beating; the reaper judges by age
                log.warning("heartbeat for %s failed", self.job_id, exc_info=True)

    def halt(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout=10)
