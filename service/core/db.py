"""Engines and sessions for SQLite (WAL) and PostgreSQL, safe across fork().

SQLite is shared by the API and several worker processes, so:

* WAL lets readers run while one writer commits, and ``busy_timeout`` makes a writer
  wait for the lock instead of failing;
* write transactions start with ``BEGIN IMMEDIATE``.  A deferred transaction that reads
  and then writes can fail at once with SQLITE_BUSY (the busy handler is not used when a
  snapshot must be upgraded); taking the write lock up front turns that into a wait.

RQ forks a work-horse per job.  No database handle may cross that fork: a child that
closes an inherited SQLite descriptor drops the POSIX locks its own connection holds, and
SQLite may then delete the WAL under it (its writes vanish).  So:

* engines are cached per process id: a child always opens its own connections;
* a process that forks (the worker parent) opens its databases with ``fork_safe=True``:
  no pooled connection outlives a session, and every session holds ``FORK_LOCK``, which
  the worker takes around ``fork()``.  At the moment of the fork, the parent has no open
  database handle at all.

A database that is down, restarting or out of disk is an outage, not a failure of the
job: ``transient()`` says which errors a later try of the same transaction may not hit,
and ``patiently()`` retries a whole transaction (its fencing check included, so a retry
can never write for an execution that was superseded meanwhile) with jittered
exponential backoff for a bounded time (``CASRL_DB_OUTAGE_S``).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import tenacity
from sqlalchemy import Engine, create_engine, event, text
from sqlalchemy.engine import make_url
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

log = logging.getLogger(__name__)
T = TypeVar("T")

_engines: dict[tuple[str, int, bool], Engine] = {}
_lock = threading.Lock()
#: held by every session of a fork-safe database and by the worker around ``fork()``
FORK_LOCK = threading.RLock()


def _reset_after_fork() -> None:
    """A fork taken while another thread (a reaper) held a lock must not deadlock the child.

    The parent's engines are forgotten without being disposed: disposing would close
    descriptors the parent still uses (and, for SQLite, drop this process's locks).
    """
    global _lock, FORK_LOCK
    _lock = threading.Lock()
    FORK_LOCK = threading.RLock()


os.register_at_fork(after_in_child=_reset_after_fork)


def _configure_sqlite(engine: Engine) -> None:
    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_conn: Any, _record: Any) -> None:
        dbapi_conn.isolation_level = None  # let the "begin" hook below issue BEGIN itself
        cur = dbapi_conn.cursor()
        cur.execute("PRAGMA journal_mode=WAL")
        cur.execute("PRAGMA synchronous=NORMAL")
        cur.execute("PRAGMA busy_timeout=30000")
        cur.execute("PRAGMA foreign_keys=ON")
        cur.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Any) -> None:
        mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
        conn.exec_driver_sql(f"BEGIN {mode}")


def make_engine(url: str, fork_safe: bool = False) -> Engine:
    """A new engine for ``url`` (tests use this directly; the app goes through get_engine).

    ``fork_safe``: no pool, so a connection is closed when its session ends (see above).
    """
    parsed = make_url(url)
    pool: dict[str, Any] = {"poolclass": NullPool} if fork_safe else {}
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(
            url, connect_args={"timeout": 30, "check_same_thread": False}, **(pool or {"pool_size": 20})
        )
        _configure_sqlite(engine)
        return engine
    # a connect that hangs (an unreachable host) would stall a heartbeat or a retry for the OS's TCP timeout
    return create_engine(url, pool_pre_ping=True, connect_args={"connect_timeout": 10},
                         **(pool or {"pool_size": 10, "max_overflow": 20}))


def get_engine(url: str, fork_safe: bool = False) -> Engine:
    """The engine for ``url`` in this process (a forked child gets a fresh one)."""
    key = (url, os.getpid(), fork_safe)
    with _lock:
        engine = _engines.get(key)
        if engine is None:
            engine = make_engine(url, fork_safe)
            _engines[key] = engine
        return engine


def dispose_all() -> None:
    with _lock:
        for (_, pid, _safe), engine in list(_engines.items()):
            if pid == os.getpid():
                engine.dispose()
        _engines.clear()


class Database:
    """Session factories over one engine: ``read()`` for queries, ``write()`` for changes.

    ``fork_safe``: every session holds ``FORK_LOCK`` (the engine should have no pool).
    """

    def __init__(self, engine: Engine, fork_safe: bool = False) -> None:
        self.engine = engine
        self.fork_safe = fork_safe
        self.is_sqlite = engine.dialect.name == "sqlite"
        write_engine = engine.execution_options(sqlite_begin="IMMEDIATE") if self.is_sqlite else engine
        self._read = sessionmaker(engine, expire_on_commit=False)
        self._write = sessionmaker(write_engine, expire_on_commit=False)

    @classmethod
    def from_url(cls, url: str, fork_safe: bool = False) -> Database:
        return cls(get_engine(url, fork_safe), fork_safe)

    @contextmanager
    def _guard(self) -> Iterator[None]:
        if not self.fork_safe:
            yield
            return
        with FORK_LOCK:
            yield

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self._guard(), self._read() as session:
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """One transaction: committed on success, rolled back on any exception."""
        with self._guard(), self._write() as session, session.begin():
            yield session

    @property
    def dialect(self) -> str:
        return self.engine.dialect.name

    def probe_write(self, min_free_bytes: int = 0) -> None:
        """Raises unless this database can be written now (``/health``); leaves nothing behind.

        A read proves little: a PostgreSQL in recovery, a read-only SQLite file or a full
        disk all answer ``SELECT 1``.  So a write transaction is opened, a row is updated
        and the transaction is rolled back.  SQLite may keep such a write in its page
        cache and never touch the disk, so for SQLite the free space of the file system
        holding the file is checked as well: below ``min_free_bytes`` nothing that grows
        the file (a new experiment, a metric row) can be stored.
        """
        with self._guard(), self.engine.connect() as raw:
            conn = raw.execution_options(sqlite_begin="IMMEDIATE") if self.is_sqlite else raw
            tx = conn.begin()
            try:
                conn.execute(text("UPDATE store_identity SET artifact_url = artifact_url"))
                if not self.is_sqlite:
                    conn.execute(text("SELECT pg_current_xact_id()"))  # refused by a read-only server
            finally:
                tx.rollback()
        path = self.engine.url.database
        if self.is_sqlite and path and path != ":memory:":
            stat = os.statvfs(Path(path).parent)
            free = stat.f_bavail * stat.f_frsize
            if free < min_free_bytes:
                raise OSError(f"database or disk is full: {free} bytes free on the file system of {Path(path).name}")


def transient(exc: BaseException) -> bool:
    """Whether a later try of the same transaction may succeed.

    ``OperationalError`` covers a server that is down, restarting or refusing
    connections, a dropped connection, a lock timeout and SQLite's "database or disk is
    full" and "readonly database"; ``InterfaceError`` a connection closed under us.
    Integrity and programming errors are not retried: they would fail again.
    """
    if isinstance(exc, (OperationalError, InterfaceError)):
        return True
    return isinstance(exc, DBAPIError) and bool(exc.connection_invalidated)


def describe(exc: BaseException | None) -> str:
    """``OperationalError: connection refused`` on one line, short enough for a log or a 503."""
    if exc is None:
        return "unknown error"
    first = str(getattr(exc, "orig", None) or exc).strip().splitlines()
    return f"{type(exc).__name__}: {first[0] if first else ''}"[:300]


class _OutageLog:
    """One warning when an outage starts, then one every ``every_s``: a 5-minute wait is not 300 lines."""

    def __init__(self, what: str, logger: logging.Logger, within_s: float, every_s: float = 15.0) -> None:
        self.what = what
        self.log = logger
        self.within_s = within_s
        self.every_s = every_s
        self._last = -1e9

    def __call__(self, state: tenacity.RetryCallState) -> None:
        now = time.monotonic()
        if now - self._last < self.every_s:
            return
        self._last = now
        exc = state.outcome.exception() if state.outcome is not None else None
        waited = state.seconds_since_start or 0.0
        self.log.warning("%s: %s; retrying for up to %.0fs more (waited %.1fs)", self.what, describe(exc),
                         max(0.0, self.within_s - waited), waited)


def patiently(
    fn: Callable[[], T],
    *,
    within_s: float,
    what: str,
    retry_on: Callable[[BaseException], bool] = transient,
    logger: logging.Logger | None = None,
    max_wait_s: float = 5.0,
    give_up: Callable[[], bool] | None = None,
) -> T:
    """``fn()``, retried while it raises a ``retry_on`` error, with jittered exponential backoff
    (0.2 s doubling to ``max_wait_s``), for at most ``within_s`` seconds; then the last error
    is raised.  ``fn`` must be one whole transaction (or another step that is safe to repeat).
    ``give_up()``: checked before each wait, ends the retries early (a cancel, a preemption).
    """
    logger = logger or log
    stop: Any = tenacity.stop_after_delay(within_s)
    if give_up is not None:
        stop = tenacity.stop_any(stop, lambda _state: give_up())
    retrying = tenacity.Retrying(
        retry=tenacity.retry_if_exception(retry_on),
        stop=stop,
        wait=tenacity.wait_exponential_jitter(multiplier=0.2, max=max_wait_s, jitter=0.2),
        before_sleep=_OutageLog(what, logger, within_s),
        reraise=True,
    )
    started = time.monotonic()
    result = retrying(fn)
    tries = int(retrying.statistics.get("attempt_number", 1))
    if tries > 1:
        logger.warning("%s: succeeded after %d tries (%.1fs)", what, tries, time.monotonic() - started)
    return result


_MIGRATION_LOCK = 0x6361_7372_6C  # an arbitrary constant: "casrl"


def migrate(engine: Engine, revision: str = "head") -> None:
    """``alembic upgrade head`` programmatically, on the given engine's database.

    The API and every worker migrate at start-up, possibly at the same moment: the
    upgrade runs under a lock (a PostgreSQL advisory lock, SQLite's write lock) so the
    second one finds the schema current and does nothing.
    """
    from alembic import command
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(Path(__file__).resolve().parent.parent / "migrations"))
    with engine.execution_options(sqlite_begin="IMMEDIATE").begin() as conn:
        if conn.dialect.name == "postgresql":
            conn.exec_driver_sql(f"SELECT pg_advisory_xact_lock({_MIGRATION_LOCK})")
        cfg.attributes["connection"] = conn
        command.upgrade(cfg, revision)
