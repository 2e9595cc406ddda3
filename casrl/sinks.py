"""Where per-episode metrics go.

The run loop hands each finished episode to a sink as one plain-dict record; the CLI
writes them to JSONL, the workers to the database.  A record is keyed by
``(phase, episode, cell)``: a resumed run may replay the episode that was running when
the process died, so every sink must treat a repeated key as a no-op.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

#: metric names every method emits for every episode
METRIC_NAMES = (
    "return",
    "violation_rate",
    "violation_count",
    "mse_safe",
    "mse_unsafe",
    "planning_ms",
    "wall_s",
    "steps",
)

#: metrics that depend on the machine's speed and so are excluded from determinism checks
TIMING_METRICS = frozenset({"planning_ms", "wall_s"})


def record_key(record: dict[str, Any]) -> tuple[str, int, str | None]:
    return (record["phase"], int(record["episode"]), record.get("cell"))


@runtime_checkable
class MetricsSink(Protocol):
    def write(self, records: list[dict[str, Any]]) -> None: ...


class ListSink:
    """Keeps records in memory (tests, notebooks). Idempotent on the record key."""

    def __init__(self) -> None:
        self.records: list[dict[str, Any]] = []
        self._seen: set[tuple] = set()

    def write(self, records: list[dict[str, Any]]) -> None:
        for rec in records:
            key = record_key(rec)
            if key not in self._seen:
                self._seen.add(key)
                self.records.append(rec)


def _json_safe(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


class JsonlSink:
    """One JSON object per episode, appended and flushed; replays are skipped by key."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._seen: set[tuple] = set()
        if self.path.exists():
            for line in self.path.read_text().splitlines():
                if line.strip():
                    try:
                        self._seen.add(record_key(json.loads(line)))
                    except (json.JSONDecodeError, KeyError):
                        continue  # a torn last line from a crash: ignore it, it is rewritten

    def write(self, records: list[dict[str, Any]]) -> None:
        fresh = [r for r in records if record_key(r) not in self._seen]
        if not fresh:
            return
        with self.path.open("a") as fh:
            for rec in fresh:
                rec = {**rec, "metrics": {k: _json_safe(v) for k, v in rec["metrics"].items()}}
                fh.write(json.dumps(rec, sort_keys=True) + "\n")
                self._seen.add(record_key(rec))
            fh.flush()
