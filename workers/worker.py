"""``casrl worker``: an RQ forking worker with preemption handling and its own reaper.

* SIGTERM/SIGINT to the worker is forwarded to the work-horse as SIGTERM: the job stops
  at its next control step (its last finished episode is already checkpointed),
  requeues itself, and the worker then exits (RQ's warm shutdown).  A second signal is
  RQ's cold shutdown.
* The horse installs its SIGTERM handler the moment it is forked, before the job
  function is imported, so an early preemption is remembered, not fatal.
* The parent may import the library (``preload``) so each fork starts warm, but never
  initialises CUDA: the device is resolved inside the horse.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
from collections.abc import Sequence
from types import FrameType

from rq import Worker
from rq.serializers import JSONSerializer

from service.queue import connect, worker_queues
from service.settings import Settings
from service.store.db import Database, migrate
from workers import signals
from workers.reaper import ReaperThread

log = logging.getLogger(__name__)


class CasrlWorker(Worker):
    def request_stop(self, signum: int, frame: FrameType | None) -> None:
        horse = self.horse_pid
        if horse:
            log.warning("worker %s: signal %s, asking job in horse %s to checkpoint and requeue", self.name, signum, horse)
            try:
                os.kill(horse, signal.SIGTERM)
            except ProcessLookupError:
                pass
        super().request_stop(signum, frame)

    def setup_work_horse_signals(self) -> None:
        super().setup_work_horse_signals()
        signals.install_horse_handlers()


def preload_library() -> None:
    """Imports torch and the library once in the parent (CPU only; CUDA stays untouched)."""
    try:
        import casrl.run  # noqa: F401
    except ImportError:
        log.warning("casrl.run is not importable yet; horses will import on demand")
    import workers.job  # noqa: F401


def start_worker(
    settings: Settings,
    queues: Sequence[str] | None = None,
    burst: bool = False,
    name: str | None = None,
    reaper: bool = True,
    max_jobs: int | None = None,
) -> bool:
    """Runs until stopped (or the queues are empty with ``burst``); returns RQ's result."""
    migrate(Database.from_url(settings.resolved_database_url).engine)
    if settings.preload:
        preload_library()
    logicals = list(queues or settings.queues)
    redis = connect(settings.redis_url)
    worker = CasrlWorker(
        worker_queues(logicals),
        connection=redis,
        serializer=JSONSerializer,
        name=name or f"{socket.gethostname()}.{os.getpid()}",
        default_result_ttl=settings.result_ttl_s,
    )
    thread = None
    if reaper:
        thread = ReaperThread(settings)
        thread.start()
    log.info("worker %s listening on %s", worker.name, worker_queues(logicals))
    try:
        return bool(worker.work(burst=burst, max_jobs=max_jobs, logging_level="INFO"))
    finally:
        if thread is not None:
            thread.halt()
