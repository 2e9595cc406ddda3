"""What an export folder holds: its names, its manifest's format and version, and how its files are
written (atomically, hashed as they stream) and hashed again on the way back."""

from __future__ import annotations

import hashlib
import os
import re
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

FORMAT = "casrl-experiment-export"
#: the newest manifest version this service reads; it writes 1 unless the export holds an archive (2)
VERSION = 2
MANIFEST = "experiment.json"
EPISODE_COLUMNS = ("job_id", "phase", "episode", "cell", "params")
CHUNK = 1000
#: the job columns an export carries (the rest are execution details of the source store)
JOB_FIELDS = (
    "id", "env", "method", "seed", "run_key", "run_spec", "status", "attempt", "lost_count", "max_attempts",
    "episodes_done", "episodes_total", "current_phase", "current_episode", "queue", "timeout_s",
    "error", "traceback", "summary", "created_at", "started_at", "finished_at",
)
TIMES = ("created_at", "started_at", "finished_at")
#: the archive of rows a mend replaced (service.core.mending), one file per table
SUPERSEDED_METRIC_COLUMNS = (
    "job_id", "mend_id", "superseded_at", "superseded_by", "attempt", "phase", "episode", "cell", "name", "value",
)
SUPERSEDED_EPISODE_COLUMNS = (
    "job_id", "mend_id", "superseded_at", "superseded_by", "attempt", "phase", "episode", "cell", "params", "created_at",
)
SUPERSEDED_METRICS, SUPERSEDED_EPISODES = "superseded_metrics.csv", "superseded_episodes.csv"


class ExportError(ValueError):
    """A folder that is not a complete, unaltered export, or one that clashes with the store."""


class ArchiveTooLarge(ExportError):
    """An archive that unpacks to more bytes or members than this service accepts."""

    written: int = 0


#: every file an export may list in its manifest (relative to its folder)
EXPORT_FILE = re.compile(
    r"^(spec\.yaml|jobs\.json|metrics\.csv|episodes\.csv|superseded_metrics\.csv|superseded_episodes\.csv|checkpoints/[A-Za-z0-9][A-Za-z0-9_.-]{0,127}/ckpt-[0-9]{6,}\.pt)$"
)
#: the files every export holds
REQUIRED = ("spec.yaml", "jobs.json", "metrics.csv", "episodes.csv")



def atomic_write(path: Path, data: bytes) -> str:
    """Write via a temporary name and a rename; returns the SHA-256 of ``data``."""
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_bytes(data)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only still there when the write or the rename failed
    return hashlib.sha256(data).hexdigest()


def stream_to(path: Path, chunks: Iterator[bytes]) -> tuple[str, int]:
    """Stream ``chunks`` into ``path`` atomically; returns (SHA-256, data lines after the header)."""
    tmp = path.with_name(f".{path.name}.tmp")
    digest, lines = hashlib.sha256(), 0
    try:
        with tmp.open("wb") as fh:
            for chunk in chunks:
                fh.write(chunk)
                digest.update(chunk)
                lines += chunk.count(b"\n")
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)  # only still there when the write or the rename failed
    return digest.hexdigest(), max(0, lines - 1)


def sha256_of(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def iso(value: datetime | None) -> str | None:
    return None if value is None else value.isoformat()


def parse_time(value: str | None) -> datetime | None:
    return None if not value else datetime.fromisoformat(value)
