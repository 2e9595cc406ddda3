"""Checkpoint stores: the run loop saves the whole run state after every episode.

A store only moves bytes; what goes in the blob is the run loop's business.  Saves are
atomic (write to a temporary name, then rename), so a crash mid-save leaves the
previous checkpoint intact and ``latest()`` never returns a torn blob.
"""

from __future__ import annotations

import os
import re
import tempfile
from pathlib import Path
from typing import Protocol, runtime_checkable

#: a checkpoint's file name, ``ckpt-000012.pt`` (the episode count it resumes at); every store uses it
CHECKPOINT_NAME = re.compile(r"^ckpt-(\d{6,})\.pt$")


def checkpoint_file(episode: int) -> str:
    return f"ckpt-{int(episode):06d}.pt"


@runtime_checkable
class CheckpointStore(Protocol):
    def save(self, episode: int, blob: bytes) -> None: ...

    def latest(self) -> tuple[int, bytes] | None: ...


class MemoryCheckpointStore:
    """Keeps every checkpoint in memory; tests resume from any of them."""

    def __init__(self) -> None:
        self.blobs: dict[int, bytes] = {}

    def save(self, episode: int, blob: bytes) -> None:
        self.blobs[episode] = blob

    def latest(self) -> tuple[int, bytes] | None:
        if not self.blobs:
            return None
        ep = max(self.blobs)
        return ep, self.blobs[ep]


class DirectoryCheckpointStore:
    """``DIR/ckpt-000012.pt`` files; keeps the newest ``keep`` of them."""

    def __init__(self, directory: str | Path, keep: int = 2) -> None:
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.keep = keep

    def _existing(self) -> list[tuple[int, Path]]:
        found = []
        for p in self.dir.iterdir():
            m = CHECKPOINT_NAME.match(p.name)
            if m:
                found.append((int(m.group(1)), p))
        return sorted(found)

    def save(self, episode: int, blob: bytes) -> None:
        fd, tmp = tempfile.mkstemp(dir=self.dir, prefix=".ckpt-", suffix=".tmp")
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, self.dir / checkpoint_file(episode))
        for _, old in self._existing()[: -self.keep]:
            old.unlink(missing_ok=True)

    def latest(self) -> tuple[int, bytes] | None:
        existing = self._existing()
        if not existing:
            return None
        ep, path = existing[-1]
        return ep, path.read_bytes()
