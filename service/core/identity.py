"""The store's identity: what ties a database, its artifact root and its queues together.

Migration 0003 gives every database one random id.  Every process that opens the store
reads it, and the Redis queue names carry it (``casrl-<id>:cpu``), so two deployments on
one Redis never take each other's jobs, and a worker that opened the wrong database (a
missing ``DATABASE_URL`` makes a fresh SQLite file) listens on a namespace nobody
enqueues to, instead of acking someone else's jobs.

The row also records the deployment's artifact root.  A worker whose own root differs
would write checkpoints nobody else can read, so it refuses to start.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from sqlalchemy import select, update
from sqlalchemy.engine import make_url

from service.core.db import Database
from service.core.models import StoreIdentity

log = logging.getLogger(__name__)


class ForeignStore(RuntimeError):
    """This process's settings do not match the deployment its database belongs to."""


@dataclass(frozen=True)
class Identity:
    id: str
    artifact_url: str | None

    @property
    def namespace(self) -> str:
        """The prefix of this store's queue names and Redis keys."""
        return f"casrl-{self.id[:12]}"


def load_identity(db: Database) -> Identity:
    """The store's identity row (the database must be migrated)."""
    with db.read() as session:
        row = session.scalars(select(StoreIdentity).order_by(StoreIdentity.created_at)).first()
        if row is None:
            raise ForeignStore("the database has no store identity: run the migrations (any casrl process does)")
        return Identity(row.id, row.artifact_url)


def adopt_artifact_root(db: Database, artifact_url: str) -> Identity:
    """Records ``artifact_url`` as the deployment's artifact root if none is recorded yet."""
    ident = load_identity(db)
    if ident.artifact_url is None:
        with db.write() as session:
            session.execute(
                update(StoreIdentity)
                .where(StoreIdentity.id == ident.id, StoreIdentity.artifact_url.is_(None))
                .values(artifact_url=artifact_url)
            )
        ident = load_identity(db)
    return ident


def check_artifact_root(ident: Identity, artifact_url: str) -> None:
    """Raises unless ``artifact_url`` is the root the deployment records (or none is recorded)."""
    if ident.artifact_url is not None and ident.artifact_url != artifact_url:
        raise ForeignStore(
            f"this process writes artifacts to {artifact_url!r}, but the deployment of this database "
            f"({ident.namespace}) keeps them at {ident.artifact_url!r}: set ARTIFACT_URL (and "
            "CASRL_ARTIFACT_OPTIONS for S3) as on the API's machine"
        )


def redact(url: str) -> str:
    """A database URL without its password, for logs and /health."""
    try:
        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001 - a URL we cannot parse is shown as its scheme only
        return url.split(":", 1)[0] + "://..."
