"""The library's CheckpointStore over the artifact store (a directory or S3).

``jobs/<job_id>/checkpoints/ckpt-000012.pt``: the job id is server-generated, the name
is fixed, so nothing user-supplied reaches a path.  Saves go through the artifact
store's temporary-name-then-move, so ``latest()`` never sees a torn blob.
"""

from __future__ import annotations

import re

from service.store.artifacts import ArtifactStore, safe_component

_NAME = re.compile(r"^ckpt-(\d{6,})\.pt$")


class FsspecCheckpointStore:
    def __init__(self, artifacts: ArtifactStore, job_id: str, keep: int = 2) -> None:
        self.artifacts = artifacts
        self.job_id = safe_component(job_id)
        self.keep = max(1, keep)
        self._dir = ("jobs", self.job_id, "checkpoints")

    def _existing(self) -> list[int]:
        found = []
        for name in self.artifacts.list(self._dir):
            m = _NAME.match(name)
            if m:
                found.append(int(m.group(1)))
        return sorted(found)

    def save(self, episode: int, blob: bytes) -> None:
        self.artifacts.put_bytes((*self._dir, f"ckpt-{int(episode):06d}.pt"), blob)
        for old in self._existing()[: -self.keep]:
            self.artifacts.delete((*self._dir, f"ckpt-{old:06d}.pt"))

    def latest(self) -> tuple[int, bytes] | None:
        for episode in reversed(self._existing()):
            try:
                return episode, self.artifacts.get_bytes((*self._dir, f"ckpt-{episode:06d}.pt"))
            except FileNotFoundError:  # pruned by a concurrent save: take the next newest
                continue
        return None

    @property
    def uri(self) -> str:
        return self.artifacts.uri(*self._dir)
