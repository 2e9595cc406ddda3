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
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.orm import Session, sessionmaker
from sqlalchemy.pool import NullPool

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
    return create_engine(url, pool_pre_ping=True, **(pool or {"pool_size": 10, "max_overflow": 20}))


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
