"""The full metric history of an experiment as CSV, Parquet or JSON lines, streamed.

One row per stored metric value (long format), every job, every phase.  Rows are read
job by job in batches (a server-side cursor on PostgreSQL) and each batch is encoded
and sent before the next is read, so memory stays bounded by one batch whatever the
experiment's size.  The generators open their own read session: a streaming response
outlives the request handler.
"""

from __future__ import annotations

import csv
import io
import json
from collections.abc import Iterator
from typing import Any

from service.core import queries
from service.core.db import Database

COLUMNS = ("job_id", "env", "method", "seed", "phase", "episode", "cell", "name", "value")
FORMATS = {
    "csv": "text/csv; charset=utf-8",
    "jsonl": "application/x-ndjson",
    "parquet": "application/vnd.apache.parquet",
}
BATCH = 5000


def _batches(db: Database, experiment_id: str, batch: int) -> Iterator[list[tuple[Any, ...]]]:
    with db.read() as session:
        jobs = queries.job_states(session, experiment_id)
        for job in jobs:
            head = (job.id, job.env, job.method, job.seed)
            for rows in queries.iter_job_metrics(session, job.id, batch):
                yield [head + r for r in rows]


def csv_stream(db: Database, experiment_id: str, batch: int = BATCH) -> Iterator[bytes]:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(COLUMNS)
    for rows in _batches(db, experiment_id, batch):
        writer.writerows(rows)  # NULL (non-finite) values become empty fields
        yield buf.getvalue().encode()
        buf.seek(0)
        buf.truncate()
    if buf.tell():
        yield buf.getvalue().encode()


def jsonl_stream(db: Database, experiment_id: str, batch: int = BATCH) -> Iterator[bytes]:
    for rows in _batches(db, experiment_id, batch):
        yield "".join(json.dumps(dict(zip(COLUMNS, r)), allow_nan=False) + "\n" for r in rows).encode()


class _Chunks:
    """A write-only file for pyarrow that hands over what was written since the last take."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self._pos = 0
        self.closed = False

    def write(self, data: bytes) -> int:
        self._parts.append(bytes(data))
        self._pos += len(data)
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        self.closed = True

    def take(self) -> bytes:
        out = b"".join(self._parts)
        self._parts = []
        return out


def parquet_stream(db: Database, experiment_id: str, batch: int = 50_000) -> Iterator[bytes]:
    """One row group per batch; the footer goes out last."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    schema = pa.schema(
        [
            ("job_id", pa.string()),
            ("env", pa.string()),
            ("method", pa.string()),
            ("seed", pa.int64()),
            ("phase", pa.string()),
            ("episode", pa.int32()),
            ("cell", pa.string()),
            ("name", pa.string()),
            ("value", pa.float64()),
        ]
    )
    sink = _Chunks()
    writer = pq.ParquetWriter(pa.PythonFile(sink, mode="w"), schema, compression="zstd")
    pending: list[tuple[Any, ...]] = []

    def flush() -> bytes:
        cols = list(zip(*pending)) if pending else [[] for _ in COLUMNS]
        writer.write_table(pa.table({c: list(v) for c, v in zip(COLUMNS, cols)}, schema=schema))
        pending.clear()
        return sink.take()

    for rows in _batches(db, experiment_id, BATCH):
        pending.extend(rows)
        if len(pending) >= batch:
            yield flush()
    if pending:
        yield flush()
    writer.close()
    yield sink.take()


def stream(db: Database, experiment_id: str, fmt: str) -> Iterator[bytes]:
    if fmt == "csv":
        return csv_stream(db, experiment_id)
    if fmt == "jsonl":
        return jsonl_stream(db, experiment_id)
    if fmt == "parquet":
        return parquet_stream(db, experiment_id)
    raise ValueError(f"unknown export format {fmt!r}; known: {sorted(FORMATS)}")
