"""The library's pre-training cache on the artifact store, shared by every worker of a deployment.

Entries live at ``<artifact root>/pretrain/<key>.pt`` (``casrl.pretrain_cache``): sealed
like checkpoints (checksum, tensors and plain data only), written atomically, never
changed.  A worker that cannot read or write the cache runs its pre-training itself: the
cache saves time, it is never needed for a result.
"""

from __future__ import annotations

import logging

from service.core.artifacts import ArtifactStore

log = logging.getLogger(__name__)

PREFIX = "pretrain"


class ArtifactPretrainCache:
    def __init__(self, store: ArtifactStore) -> None:
        self.store = store

    def get(self, key: str) -> bytes | None:
        parts = (PREFIX, f"{key}.pt")
        try:
            return self.store.get_bytes(parts) if self.store.exists(parts) else None
        except OSError:
            log.warning("pre-training cache entry %s could not be read; pre-training afresh", key[:12], exc_info=True)
            return None

    def put(self, key: str, blob: bytes) -> None:
        parts = (PREFIX, f"{key}.pt")
        try:
            if not self.store.exists(parts):
                self.store.put_bytes(parts, blob)
        except OSError:
            log.warning("pre-training cache entry %s could not be written; the run goes on", key[:12], exc_info=True)
