"""Alembic environment: runs on the connection handed in by ``service.core.db.migrate``.

There is no alembic.ini: the service migrates itself at start-up, so the URL always
comes from the service's settings, never from a second config file that could disagree.
"""

from __future__ import annotations

from alembic import context

from service.core.models import Base

config = context.config
target_metadata = Base.metadata


def run_migrations_online() -> None:
    connection = config.attributes.get("connection")
    if connection is None:
        from sqlalchemy import create_engine

        from service.core.settings import get_settings

        engine = create_engine(get_settings().resolved_database_url)
        with engine.begin() as conn:
            _run(conn)
        return
    _run(connection)


def _run(connection) -> None:  # type: ignore[no-untyped-def]
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
    )
    with context.begin_transaction():
        context.run_migrations()


if context.is_offline_mode():
    raise SystemExit("offline migrations are not supported; the service migrates at start-up")
run_migrations_online()
