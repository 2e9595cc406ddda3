"""The library's MetricsSink, writing straight into the database.

No buffering across calls on purpose: the run loop saves a checkpoint right after it
hands an episode to the sink, and a resumed run starts after the checkpointed episode.
A record still sitting in a buffer when the process dies would never be replayed, so
each ``write()`` is one committed transaction (one batch: an episode's records, e.g. all
grid cells of an evaluation) before it returns.

With ``attempt`` each batch is fenced: once this execution is superseded, ``write()``
raises ``Superseded`` and the run stops without a single row landing.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from sqlalchemy.exc import OperationalError

from service.core.db import Database
from service.core.records import write_records

log = logging.getLogger(__name__)


class DbMetricsSink:
    def __init__(
        self, db: Database, experiment_id: str, job_id: str, retries: int = 5, attempt: int | None = None
    ) -> None:
        self.db = db
        self.experiment_id = experiment_id
        self.job_id = job_id
        self.attempt = attempt
        self.retries = retries
        self.rows_written = 0

    def write(self, records: list[dict[str, Any]]) -> None:
        if not records:
            return
        delay = 0.2
        for attempt in range(self.retries + 1):
            try:
                with self.db.write() as session:
                    self.rows_written += write_records(
                        session, self.experiment_id, self.job_id, records, attempt=self.attempt
                    )
                return
            except OperationalError:
                # a database restart or a long lock: the write is idempotent, so just try again
                if attempt == self.retries:
                    raise
                log.warning("metrics write failed, retrying in %.1fs", delay, exc_info=True)
                time.sleep(delay)
                delay = min(delay * 2, 5.0)
