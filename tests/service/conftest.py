"""Real parts for the service tests: a Redis db of this run's own, SQLite and PostgreSQL.

The Redis db is leased for the whole run (``svc_helpers.lease_redis_db``), so two test
runs on one machine never flush each other's queues.

PostgreSQL runs in a schema made for this test session and dropped at the end; each
test truncates the tables, so tests never see each other's rows.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import create_engine, text

from service.core.settings import Settings
from svc_helpers import lease_redis_db, make_settings, require_or_skip
from service.core import db as dbmod
from service.core.db import Database, make_engine, migrate

REDIS_BASE = os.environ.get("CASRL_TEST_REDIS_URL", "redis://127.0.0.1:6379/0")
PG_BASE = os.environ.get("CASRL_TEST_PG_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
TABLES = ("events", "superseded_metrics", "superseded_episodes", "metrics", "episodes", "jobs", "experiments")



@pytest.fixture(autouse=True)
def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)


@pytest.fixture(scope="session")
def redis_run_url() -> Iterator[str]:
    """A Redis db leased for this test run only."""
    try:
        url, release = lease_redis_db(REDIS_BASE)
    except redis.ConnectionError:
        require_or_skip(f"no Redis at {REDIS_BASE}")
    yield url
    release()


@pytest.fixture
def redis_url(redis_run_url: str) -> Iterator[str]:
    client = redis.Redis.from_url(redis_run_url)
    client.flushdb()
    yield redis_run_url
    client.flushdb()


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    schema = f"casrl_test_{uuid.uuid4().hex[:8]}"
    admin = create_engine(PG_BASE)
    try:
        with admin.begin() as conn:
            conn.execute(text(f"CREATE SCHEMA {schema}"))
    except Exception as exc:  # noqa: BLE001
        require_or_skip(f"no PostgreSQL at {PG_BASE}: {exc}")
    url = f"{PG_BASE}?options=-csearch_path%3D{schema}"
    migrate(make_engine(url))
    yield url
    dbmod.dispose_all()
    with admin.begin() as conn:
        conn.execute(text(f"DROP SCHEMA {schema} CASCADE"))
    admin.dispose()


def _truncate(database: Database) -> None:
    with database.write() as s:
        if database.is_sqlite:
            for t in TABLES:
                s.execute(text(f"DELETE FROM {t}"))
        else:
            s.execute(text(f"TRUNCATE {', '.join(TABLES)} CASCADE"))
            # the session's one schema keeps its identity (so its queue namespace), but the
            # artifact root an earlier test's API adopted is that test's: forget it, or a
            # later test's worker (another tmp_path) refuses to serve this store
            s.execute(text("UPDATE store_identity SET artifact_url = NULL"))


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'casrl.db'}"
        migrate(dbmod.get_engine(url))
        return url
    url = request.getfixturevalue("pg_url")
    _truncate(Database.from_url(url))
    return url


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'casrl.db'}"
    migrate(dbmod.get_engine(url))
    return url


@pytest.fixture
def database(db_url: str) -> Database:
    return Database.from_url(db_url)


@pytest.fixture
def settings(tmp_path: Path, db_url: str, redis_url: str) -> Settings:
    return make_settings(tmp_path, db_url, redis_url)


