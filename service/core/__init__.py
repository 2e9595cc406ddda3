"""The durable store: metadata in SQL (SQLite or PostgreSQL), artifacts behind fsspec.

Shared by the API and the workers; the library knows nothing about it.
"""

from service.store.artifacts import ArtifactStore, open_store
from service.store.db import Database, get_engine, make_engine, migrate

__all__ = ["ArtifactStore", "Database", "get_engine", "make_engine", "migrate", "open_store"]
