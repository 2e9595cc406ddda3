"""Each experiment's metric values in memory, kept current from the event log.

Reading one metric of a large experiment from the database (100 jobs x 500 episodes =
50,000 rows through an index that does not cover ``value``) costs about 100 ms on
SQLite, on every request, while a dashboard polls during a run.  The event log already
carries every new record, in commit order (``seq``), so a column is read from the
table once and then brought up to date by the events after the ``seq`` it reflects.

Correctness rests on two properties of the store:

* ``experiments.event_seq`` is read *before* the rows: every event up to it has
  committed, so its rows are in the table read afterwards, and anything newer arrives
  as an event later.  Rows seen both ways are the same rows.
* Rows are first-write-wins (``ON CONFLICT DO NOTHING``), and a replayed batch's event
  may repeat rows that already exist; applying events first-write-wins in ``seq``
  order reproduces the table exactly.
* The one exception is a mend (``service.core.mending``): a retry whose replay diverged
  moves the job's rows from the divergence point on to the archive.  Its
  ``job.record_diverged`` event commits in the same transaction as, and just before,
  the ``metrics`` event of the batch that replaces them.  Applying it drops the job's
  values from that point on (schedule order) from every loaded column, so the
  following ``metrics`` events fill them with the retry's values.  A column loaded from
  a table that already held the retry's rows loses them at that event and gets them
  back from the same later events, so the result is still the table.

The cache is per process (each API worker has its own); a miss only costs time.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.core import queries
from service.core.events import events_after
from service.core.mending import DIVERGED_EVENT

Key = tuple[str, str]  # (phase, metric name)

#: beyond this many events behind, re-reading the table is cheaper than replaying them
MAX_CATCHUP_EVENTS = 20_000
_PAGE = 1000


def _key(job: int, episode: int, cell: int) -> int:
    """One int per (job, episode, cell): jobs < 2^19, episodes < 2^24, cells < 2^20."""
    return (job << 44) | (episode << 20) | cell


def row_keys(job: np.ndarray, episode: np.ndarray, cell: np.ndarray) -> np.ndarray:
    """:func:`_key` of every row at once (int64)."""
    return (job.astype(np.int64) << 44) | (episode.astype(np.int64) << 20) | cell.astype(np.int64)


class Column:
    """One (phase, metric) of one experiment: growable arrays and a first-write-wins key set."""

    def __init__(self, capacity: int = 1024) -> None:
        self.job = np.empty(capacity, dtype=np.int32)
        self.episode = np.empty(capacity, dtype=np.int32)
        self.cell = np.empty(capacity, dtype=np.int32)
        self.value = np.empty(capacity, dtype=np.float64)
        self.size = 0
        self._keys: set[int] = set()

    def _grow(self, need: int) -> None:
        cap = max(need, 2 * len(self.value))
        for name in ("job", "episode", "cell", "value"):
            old = getattr(self, name)
            new = np.empty(cap, dtype=old.dtype)
            new[: self.size] = old[: self.size]
            setattr(self, name, new)

    def add(self, job: int, episode: int, cell: int, value: float | None) -> None:
        key = _key(job, episode, cell)
        if key in self._keys:  # first write wins, as in the table
            return
        self._keys.add(key)
        if self.size == len(self.value):
            self._grow(self.size + 1)
        i = self.size
        self.job[i], self.episode[i], self.cell[i] = job, episode, cell
        self.value[i] = np.nan if value is None else value
        self.size = i + 1

    def extend_unique(self, job: np.ndarray, episode: np.ndarray, cell: np.ndarray, value: np.ndarray) -> None:
        """Appends rows known to be new and distinct (a table read into an empty column)."""
        n = len(value)
        if self.size + n > len(self.value):
            self._grow(self.size + n)
        end = self.size + n
        self.job[self.size : end], self.episode[self.size : end] = job, episode
        self.cell[self.size : end], self.value[self.size : end] = cell, value
        self._keys.update(row_keys(job, episode, cell).tolist())
        self.size = end

    def drop_job(self, job: int, from_episode: int = 0) -> int:
        """Removes ``job``'s rows with ``episode >= from_episode`` (a mend superseded them); returns how many.

        The kept rows go into fresh arrays: a snapshot taken earlier goes on reading the
        old ones, which never change under it.
        """
        n = self.size
        gone = (self.job[:n] == job) & (self.episode[:n] >= from_episode)
        dropped = int(gone.sum())
        if not dropped:
            return 0
        self._keys.difference_update(row_keys(self.job[:n][gone], self.episode[:n][gone], self.cell[:n][gone]).tolist())
        keep = ~gone
        for name in ("job", "episode", "cell", "value"):
            old = getattr(self, name)
            new = np.empty(len(old), dtype=old.dtype)
            kept = old[:n][keep]
            new[: len(kept)] = kept
            setattr(self, name, new)
        self.size = n - dropped
        return dropped

    def snapshot(self) -> ColumnView:
        """Arrays up to the current size; positions below it never change, so no copy."""
        n = self.size
        return ColumnView(self.job[:n], self.episode[:n], self.cell[:n], self.value[:n])


@dataclass(frozen=True)
class ColumnView:
    job: np.ndarray
    episode: np.ndarray
    cell: np.ndarray
    value: np.ndarray


class ExperimentFrame:
    """The loaded columns of one experiment and the event ``seq`` they reflect."""

    def __init__(self, experiment_id: str) -> None:
        self.experiment_id = experiment_id
        self.seq = 0
        self.columns: dict[Key, Column] = {}
        self.job_index: dict[str, int] = {}
        self.cell_index: dict[str, int] = {}
        self.lock = threading.Lock()

    def job_code(self, job_id: str) -> int:
        code = self.job_index.get(job_id)
        if code is None:
            code = self.job_index[job_id] = len(self.job_index)
        return code

    def cell_code(self, cell: str | None) -> int:
        cell = "" if cell is None else str(cell)
        code = self.cell_index.get(cell)
        if code is None:
            code = self.cell_index[cell] = len(self.cell_index)
        return code

    @property
    def cell_ids(self) -> list[str]:
        return list(self.cell_index)

    # ------------------------------------------------------------------ loading
    def _load(self, session: Session, key: Key) -> None:
        rows = queries.metric_values(session, self.experiment_id, *key)
        col = Column(max(1024, len(rows)))
        if rows:
            jobs, episodes, cells, values = zip(*rows)
            job_code, cell_code = self.job_code, self.cell_code
            col.extend_unique(
                np.array([job_code(j) for j in jobs], dtype=np.int32),
                np.array(episodes, dtype=np.int32),
                np.array([cell_code(c) for c in cells], dtype=np.int32),
                np.array(values, dtype=np.float64),  # None (a non-finite value) -> NaN
            )
        self.columns[key] = col

    def _drop_superseded(self, job_id: str, payload: dict[str, Any]) -> None:
        """A ``job.record_diverged`` event: the job's values from its divergence point on are no longer the record."""
        rank, episode = PHASES.index(payload["phase"]), int(payload["episode"])
        job = self.job_code(job_id)
        for (phase, _name), col in self.columns.items():
            at = PHASES.index(phase) if phase in PHASES else -1
            if at > rank:
                col.drop_job(job)
            elif at == rank:
                col.drop_job(job, episode)

    def _apply(self, session: Session, upto: int) -> None:
        after = self.seq
        while after < upto:
            events = events_after(session, self.experiment_id, after, limit=_PAGE)
            if not events:
                break
            for ev in events:
                if ev.kind == DIVERGED_EVENT and ev.job_id:
                    self._drop_superseded(ev.job_id, ev.payload or {})
                elif ev.kind == "metrics" and ev.job_id:
                    job = self.job_code(ev.job_id)
                    for rec in (ev.payload or {}).get("records", []):
                        metrics = rec.get("metrics") or {}
                        for (phase, name), col in self.columns.items():
                            if rec.get("phase") == phase and name in metrics:
                                col.add(job, int(rec["episode"]), self.cell_code(rec.get("cell")), metrics[name])
                after = ev.seq
        self.seq = max(self.seq, after)

    def refresh(self, session: Session, keys: Iterable[Key]) -> bool:
        """Brings the loaded columns up to date and loads the missing ones; False if no experiment."""
        seq = queries.event_seq(session, self.experiment_id)
        if seq is None:
            return False
        if not self.columns:
            self.seq = seq  # nothing loaded yet: the reads below see everything up to seq
        elif seq - self.seq > MAX_CATCHUP_EVENTS:
            reload = list(self.columns)
            self.columns.clear()
            self.seq = seq
            for key in reload:
                self._load(session, key)
        elif seq > self.seq:
            self._apply(session, seq)
        self.seq = max(self.seq, seq)
        for key in keys:
            if key not in self.columns:
                self._load(session, key)
        return True


class MetricCache:
    """A few experiments' frames, least recently used first out.

    ``enabled=False`` reads every column from the table on every call: the baseline the
    benchmark compares against, and an escape hatch.
    """

    def __init__(self, max_experiments: int = 8, enabled: bool = True) -> None:
        self.max_experiments = max_experiments
        self.enabled = enabled
        self._frames: OrderedDict[str, ExperimentFrame] = OrderedDict()
        self._lock = threading.Lock()

    def _frame(self, experiment_id: str) -> ExperimentFrame:
        with self._lock:
            frame = self._frames.get(experiment_id)
            if frame is None:
                frame = self._frames[experiment_id] = ExperimentFrame(experiment_id)
            self._frames.move_to_end(experiment_id)
            while len(self._frames) > self.max_experiments:
                self._frames.popitem(last=False)
            return frame

    def read(self, session: Session, experiment_id: str, keys: Iterable[Key]) -> Snapshot | None:
        """Current columns for ``keys`` (None if the experiment does not exist)."""
        keys = list(dict.fromkeys(keys))
        frame = self._frame(experiment_id) if self.enabled else ExperimentFrame(experiment_id)
        with frame.lock:
            if not frame.refresh(session, keys):
                return None
            return Snapshot(
                seq=frame.seq,
                job_index=dict(frame.job_index),
                cell_ids=frame.cell_ids,
                columns={k: frame.columns[k].snapshot() for k in keys},
            )

    def clear(self) -> None:
        with self._lock:
            self._frames.clear()


@dataclass(frozen=True)
class Snapshot:
    """What one request reads: consistent columns, and the codes they use."""

    seq: int
    job_index: dict[str, int]
    cell_ids: list[str]
    columns: dict[Key, ColumnView]
    #: phase -> episode counts of the ceiling columns derived for it (service.results.ceiling)
    ceiling: dict[str, Any] = field(default_factory=dict)
