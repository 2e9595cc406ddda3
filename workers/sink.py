"""The library's MetricsSink, writing straight into the database.

No buffering across calls on purpose: the run loop saves a checkpoint right after it
hands an episode to the sink, and a resumed run starts after the checkpointed episode.
A record still sitting in a buffer when the process dies would never be replayed, so
each ``write()`` is one committed transaction (one batch: an episode's records, e.g. all
grid cells of an evaluation) before it returns.

A database that is down, restarting or out of disk pauses the run instead of failing it:
the batch is retried (``service.core.db.patiently``) for up to ``outage_s``
(``CASRL_DB_OUTAGE_S``), and the run loop simply waits inside ``write()``.  The batch is
idempotent on its unique keys, so a retry after a commit whose answer was lost writes
nothing twice.

With ``attempt`` each batch is fenced: once this execution is superseded, ``write()``
raises ``Superseded`` and the run stops without a single row landing.  Each retry is a
new transaction that runs the fence again, so a batch retried across an outage is still
refused if the job was handed to another execution meanwhile.
"""

from __future__ import annotations

import logging
from typing import Any

from service.core.db import Database, patiently
from service.core.records import write_records

log = logging.getLogger(__name__)


class DbMetricsSink:
    def __init__(
        self, db: Database, experiment_id: str, job_id: str, outage_s: float = 300.0, attempt: int | None = None
    ) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.job_id = job_id
        self.attempt = attempt
        self.outage_s = outage_s
        self.rows_written = 0

    def write(self, records: list[dict[str, Any]]) -> None:
        if not records:
            return

        def once() -> int:
            with self.db.write() as session:
                return write_records(session, self.experiment_id, self.job_id, records, attempt=self.attempt)

        self.rows_written += patiently(once, within_s=self.outage_s, what=f"metrics of {self.job_id}", logger=log)
