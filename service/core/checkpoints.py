"""The library's CheckpointStore over the artifact store (a directory or S3).

``jobs/<job_id>/checkpoints/ckpt-000012.pt``: the job id is server-generated, the name
is fixed, so nothing user-supplied reaches a path.  Saves go through the artifact
store's temporary-name-then-move, so ``latest()`` never sees a torn blob, and a failed
save leaves no temporary file behind.

A checkpoint the library refuses (torn, altered, or holding anything but tensors and
plain data: ``casrl.checkpoint.decode_state``) is set aside: renamed to
``ckpt-000012.pt.corrupt`` (kept for a person to look at), logged, and recorded in the
job's events (``job.checkpoint_set_aside``), and the run resumes from the next covered
checkpoint.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from casrl.checkpoint import CHECKPOINT_NAME, aside_name, checkpoint_file
from service.core.artifacts import ArtifactStore, safe_component
from service.core.fencing import Superseded

log = logging.getLogger(__name__)

#: the event a set-aside checkpoint is recorded as (payload: episode, file, set_aside_as, reason, attempt)
SET_ASIDE_EVENT = "job.checkpoint_set_aside"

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

    def set_aside(self, episode: int, reason: str) -> str:
        """Renames checkpoint ``episode`` to ``ckpt-….pt.corrupt`` (kept, never a candidate again); returns the new name."""
        name = checkpoint_file(episode)
        target = aside_name(set(self.artifacts.list(self._dir)).__contains__, name)
        self.artifacts.move((*self._dir, name), (*self._dir, target))
        log.warning("checkpoint %s of job %s set aside as %s: %s", name, self.job_id, target, reason)
        return target

    @property
    def uri(self) -> str:
        return self.artifacts.uri(*self._dir)


class CoveredCheckpoints:
    """The library's CheckpointStore for one execution: covered resumes, fenced saves.

    ``planned``: the run's schedule as episode keys, in order (checkpoint ``k`` means
    ``planned[:k]`` are done); ``stored()``: the keys the database holds;
    ``current()``: whether this execution is still the job's current one;
    ``on_set_aside(episode, file, set_aside_as, reason)``: records a checkpoint the library
    refused (``event_recorder`` writes it to the job's events).
    """

    def __init__(
        self,
        inner: FsspecCheckpointStore,
        planned: Sequence[tuple[str, int, str]],
        stored: Callable[[], set[tuple[str, int, str]]],
        current: Callable[[], bool],
        on_set_aside: Callable[[int, str, str, str], None] | None = None,
    ) -> None:
        self.inner = inner
        self.planned = list(planned)
        self.stored = stored
        self.current = current
        self.on_set_aside = on_set_aside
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

    def set_aside(self, episode: int, reason: str) -> None:
        """The library refused checkpoint ``episode``: rename it, record why; ``latest()`` then skips it."""
        if not self.current():
            raise Superseded(f"setting aside checkpoint {episode} of a superseded execution")
        target = self.inner.set_aside(episode, reason)
        if self.on_set_aside is not None:
            self.on_set_aside(episode, checkpoint_file(episode), target, reason)

    @property
    def uri(self) -> str:
        return self.inner.uri


def event_recorder(db: Any, experiment_id: str, job_id: str, attempt: int) -> Callable[[int, str, str, str], None]:
    """``CoveredCheckpoints.on_set_aside`` that appends a ``job.checkpoint_set_aside`` event for the job."""
    from service.core.events import append_event

    def record(episode: int, file: str, set_aside_as: str, reason: str) -> None:
        with db.write() as session:
            append_event(
                session, experiment_id, SET_ASIDE_EVENT,
                {"episode": episode, "file": file, "set_aside_as": set_aside_as, "reason": reason, "attempt": attempt},
                job_id=job_id,
            )

    return record
