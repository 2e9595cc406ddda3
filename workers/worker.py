"""``casrl worker``: an RQ forking worker with preemption handling and its own reaper.

* SIGTERM/SIGINT to the worker is forwarded to the work-horse as SIGTERM: the job stops
  at its next control step (its last finished episode is already checkpointed),
  requeues itself, and the worker then exits (RQ's warm shutdown).  A second signal is
  RQ's cold shutdown.
* The horse installs its SIGTERM handler the moment it is forked, before the job
  function is imported, so an early preemption is remembered, not fatal.
* The horse dies with its worker (``PR_SET_PDEATHSIG``): a SIGKILLed worker leaves no
  orphan that goes on running a job nobody supervises.
* No database handle crosses the fork: the parent's databases are fork-safe (no pool,
  every session under ``FORK_LOCK``) and the fork takes that lock.
* The worker serves its store's namespace only (``service.core.identity``), and
  refuses to start when its settings cannot be the deployment's: an artifact root
  other than the one the database records, or a database that no deployment on this
  Redis uses while another one does.
* Redis going away is a pause: commands retry with backoff, and when RQ's loop gives
  up, the worker waits for its horse, reconnects and starts a fresh loop.
* The parent may import the library (``preload``) so each fork starts warm, but never
  initialises CUDA: the device is resolved inside the horse.
"""

from __future__ import annotations

import ctypes
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Sequence
from types import FrameType
from typing import Any

from redis import Redis
from redis.exceptions import RedisError
from rq import Worker
from rq.serializers import JSONSerializer

from service.core.presence import Beacon
from service.core.queue import (
    announce,
    backoff,
    connect,
    deployments,
    namespaced,
    register_deployment,
    withdraw,
    worker_queues,
)
from service.core import db as dbmod
from service.core.db import Database, migrate
from service.core.identity import ForeignStore, Identity, adopt_artifact_root, check_artifact_root, redact
from service.core.reaper import ReaperThread
from service.core.settings import Settings
from workers import signals

log = logging.getLogger(__name__)


def _rq_level() -> int:
    """RQ's own level: INFO unless the CLI quietened ``rq.worker`` (``casrl -v`` keeps it)."""
    return logging.getLogger("rq.worker").level or logging.INFO

_PR_SET_PDEATHSIG = 1


def die_with_parent(parent_pid: int) -> None:
    """Asks the kernel to SIGKILL this process when its parent dies (Linux; elsewhere a no-op)."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent_pid:  # the parent died before prctl took effect
        os._exit(1)


def guarded_fork() -> int:
    """``os.fork()`` while no fork-safe database session is open in this process."""
    with dbmod.FORK_LOCK:
        return os.fork()


class CasrlWorker(Worker):
    #: set on SIGTERM/SIGINT: RQ records a stop only when busy (an idle worker just leaves its
    #: loop), so without this flag the supervisor below would take an idle stop for a lost
    #: Redis and start a new incarnation
    stop_signalled = False

    def request_stop(self, signum: int, frame: FrameType | None) -> None:
        self.stop_signalled = True
        horse = self.horse_pid
        if horse:
            log.warning("worker %s: signal %s, asking job in horse %s to checkpoint and requeue", self.name, signum, horse)
            try:
                os.kill(horse, signal.SIGTERM)
            except ProcessLookupError:
                pass
        super().request_stop(signum, frame)

    def fork_work_horse(self, job: Any, queue: Any) -> None:
        """RQ's fork, with no database handle open at the moment of ``fork()`` and a horse
        that cannot outlive this worker."""
        parent = os.getpid()
        child_pid = guarded_fork()
        os.environ["RQ_WORKER_ID"] = self.name
        os.environ["RQ_JOB_ID"] = job.id
        if child_pid == 0:
            die_with_parent(parent)
            os.setpgrp()
            self.main_work_horse(job, queue)
            os._exit(0)  # just in case
        else:
            self._horse_pid = child_pid
            self.procline(f"Forked {child_pid} at {time.time()}")

    def setup_work_horse_signals(self) -> None:
        super().setup_work_horse_signals()
        signals.install_horse_handlers()


def preload_library() -> None:
    """Imports torch and every module of the library once in the parent (CPU only; CUDA stays untouched).

    Every module, not only the run loop: one that a horse imported for itself would be read from
    disk when its job reached it, so an edit to the source tree during a study would hand the job
    half old, half new code.  Loaded here, each horse runs what its parent loaded, and
    ``CASRL_LIBRARY_SOURCE`` (the fingerprint of that source) goes into every job's summary.
    """
    try:
        from casrl.source import load_pinned
    except ImportError:
        log.warning("the library is not importable yet; horses will import it on demand")
    else:
        load_pinned()
    import workers.job  # noqa: F401


def check_deployment(redis: Redis, ident: Identity, db: Database, database_url: str) -> None:
    """Refuses a worker whose database no deployment on this Redis uses, while another does.

    A worker started without ``DATABASE_URL`` opens a fresh SQLite file: its namespace
    is new and its database empty, and nobody will ever enqueue to it.  Serving it would
    look healthy and do nothing, so the worker says so and exits instead.
    """
    from sqlalchemy import func, select

    from service.core.models import Job

    known = deployments(redis)
    if not known or ident.namespace in known:
        return
    with db.read() as session:
        jobs = session.scalar(select(func.count()).select_from(Job)) or 0
    if jobs:
        return  # a real store whose API has not announced it yet
    raise ForeignStore(
        f"this worker's database {redact(database_url)} (store {ident.namespace}) is empty and belongs to no "
        f"deployment on this Redis, which serves {sorted(known)}: set DATABASE_URL (and ARTIFACT_URL) "
        "as on the API's machine"
    )


def open_store_identity(settings: Settings) -> tuple[Database, Identity]:
    """Migrates, reads the store identity and checks this process's artifact root against it."""
    db = Database.from_url(settings.resolved_database_url, fork_safe=True)
    migrate(db.engine)
    ident = adopt_artifact_root(db, settings.resolved_artifact_url)
    check_artifact_root(ident, settings.resolved_artifact_url)
    return db, ident


def start_worker(
    settings: Settings,
    queues: Sequence[str] | None = None,
    burst: bool = False,
    name: str | None = None,
    reaper: bool = True,
    max_jobs: int | None = None,
) -> bool:
    """Runs until stopped (or the queues are empty with ``burst``); returns whether it worked.

    Raises ``ForeignStore`` when this worker cannot serve the deployment (see above).
    """
    db, ident = open_store_identity(settings)
    logicals = list(queues or settings.queues)
    name = name or f"{socket.gethostname()}.{os.getpid()}"
    redis = connect(settings.redis_url, retries=8)
    check_deployment(redis, ident, db, settings.resolved_database_url)
    if settings.preload:
        preload_library()
    physical = [namespaced(ident.namespace, q) for q in worker_queues(logicals)]
    os.environ["CASRL_WORKER_NAME"] = name  # the horse records it in the job row
    print(
        f"casrl worker {name}: store {redact(settings.resolved_database_url)}  namespace {ident.namespace}  "
        f"artifacts {settings.resolved_artifact_url}  queues {','.join(logicals)}  redis {redact(settings.redis_url)}",
        flush=True,
    )
    info = {"name": name, "host": socket.gethostname(), "pid": os.getpid(), "queues": logicals,
            "artifact_url": settings.resolved_artifact_url}

    def beat() -> None:
        announce(redis, ident.namespace, name, {**info, "at": time.time()})
        register_deployment(redis, ident.namespace, {"artifact_url": ident.artifact_url})

    presence = Beacon(beat, on_halt=lambda: withdraw(redis, ident.namespace, name))
    presence.start()
    thread = None
    if reaper:
        from service.core.queue import JobQueue

        thread = ReaperThread(settings, db, JobQueue(connect(settings.redis_url, socket_timeout=10.0), settings,
                                                     ident.namespace))
        thread.start()
    worked = False
    try:
        for incarnation in range(1_000_000):
            worker = CasrlWorker(
                physical,
                connection=redis,
                serializer=JSONSerializer,
                name=name if incarnation == 0 else f"{name}-r{incarnation}",
                default_result_ttl=settings.result_ttl_s,
            )
            log.info("worker %s listening on %s", worker.name, physical)
            try:
                worked = bool(worker.work(burst=burst, max_jobs=max_jobs, logging_level=_rq_level())) or worked
            except RedisError:
                log.warning("worker %s: Redis failed during the work loop", worker.name, exc_info=True)
            if burst or max_jobs is not None or worker._stop_requested or worker.stop_signalled:
                return worked
            if not _reconnect(worker, redis):
                return worked
        return worked
    finally:
        presence.halt()
        if thread is not None:
            thread.halt()


def _reconnect(worker: CasrlWorker, redis: Redis) -> bool:
    """After RQ's loop quit on a Redis error: wait for the horse, then for Redis.

    Returns False when a stop signal arrived meanwhile.  Signals are forwarded to a
    running horse exactly as in the work loop.
    """
    stop = threading.Event()
    horse = worker.horse_pid

    def on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()
        if horse:
            try:
                os.kill(horse, signal.SIGTERM)
            except ProcessLookupError:
                pass

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        if horse:
            try:
                os.waitpid(horse, 0)  # the job keeps its own state in the database
            except ChildProcessError:
                pass
        schedule = backoff()
        failures = 0
        while not stop.is_set():
            try:
                if redis.ping():
                    log.warning("worker %s: Redis answers again; resuming", worker.name)
                    return True
            except RedisError:
                pass
            failures += 1
            stop.wait(schedule.compute(failures))
        return False
    finally:
        for s, h in old.items():
            signal.signal(s, h)
