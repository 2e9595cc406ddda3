"""The library's CheckpointStore over the artifact store (a directory or S3).

``jobs/<job_id>/checkpoints/ckpt-000012.pt``: the job id is server-generated, the name
is fixed, so nothing user-supplied reaches a path.  Saves go through the artifact
store's temporary-name-then-move, so ``latest()`` never sees a torn blob.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence

from casrl.checkpoint import CHECKPOINT_NAME, checkpoint_file
from service.core.artifacts import ArtifactStore, safe_component
from service.core.fencing import Superseded

log = logging.getLogger(__name__)



class FsspecCheckpointStore:
    def __init__(self, artifacts: ArtifactStore, job_id: str, keep: int = 2) -> None:
        self.artifacts = artifacts
        self.job_id = safe_component(job_id)
        self.keep = max(1, keep)
        self._dir = ("jobs", self.job_id, "checkpoints")

    def _existing(self) -> list[int]:
        found = []
        for name in self.artifacts.list(self._dir):
            m = CHECKPOINT_NAME.match(name)
            if m:
                found.append(int(m.group(1)))
        return sorted(found)

    def save(self, episode: int, blob: bytes) -> None:
        self.artifacts.put_bytes((*self._dir, checkpoint_file(episode)), blob)
        for old in self._existing()[: -self.keep]:
            self.artifacts.delete((*self._dir, checkpoint_file(old)))

    def latest(self) -> tuple[int, bytes] | None:
        return next(self.newest_first(), None)

    def newest_first(self) -> Iterator[tuple[int, bytes]]:
        for episode in reversed(self._existing()):
            try:
                yield episode, self.artifacts.get_bytes((*self._dir, checkpoint_file(episode)))
            except FileNotFoundError:  # pruned by a concurrent save: take the next newest
                continue

    @property
    def uri(self) -> str:
        return self.artifacts.uri(*self._dir)


class CoveredCheckpoints:
    """The library's CheckpointStore for one execution: covered resumes, fenced saves.

    ``planned``: the run's schedule as episode keys, in order (checkpoint ``k`` means
    ``planned[:k]`` are done); ``stored()``: the keys the database holds;
    ``current()``: whether this execution is still the job's current one.
    """

    def __init__(
        self,
        inner: FsspecCheckpointStore,
        planned: Sequence[tuple[str, int, str]],
        stored: Callable[[], set[tuple[str, int, str]]],
        current: Callable[[], bool],
    ) -> None:
        self.inner = inner
        self.planned = list(planned)
        self.stored = stored
        self.current = current
        self.resumed_from: int | None = None

    def save(self, episode: int, blob: bytes) -> None:
        if not self.current():
            raise Superseded(f"checkpoint {episode} of a superseded execution")
        self.inner.save(episode, blob)

    def latest(self) -> tuple[int, bytes] | None:
        have = self.stored()
        for episode, blob in self.inner.newest_first():
            missing = [k for k in self.planned[:episode] if k not in have]
            if not missing:
                self.resumed_from = episode
                return episode, blob
            log.warning(
                "checkpoint %s of %s is not covered by the store (%d episodes missing, first %s): not resuming from it",
                episode, self.inner.job_id, len(missing), missing[0],
            )
        self.resumed_from = 0
        return None

    @property
    def uri(self) -> str:
        return self.inner.uri
