"""A new experiment: the spec's jobs stored, with their contract, and queued.

``service.experiments.resubmit.submit`` is the entry point: it reuses finished work
and calls :func:`create_experiment` when nothing can be reused.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass

from sqlalchemy import insert, select
from sqlalchemy.orm import Session

from service.core.events import append_event
from service.core.jobs import job_row
from service.core.models import Experiment, Job
from service.core.queue import Delivery, physical_queue
from service.core.settings import Settings
from service.core.types import utcnow
from service.experiments.spec import ExperimentSpec


class IdempotencyConflict(Exception):
    """The Idempotency-Key was used before with a different spec."""


#: what :func:`new_experiment_id` makes (the routes' path pattern, and how a reader tells an id from a path)
EXPERIMENT_ID = r"^exp_[0-9a-f]{16}$"


def new_experiment_id() -> str:
    return "exp_" + uuid.uuid4().hex[:16]


@dataclass
class Created:
    experiment: Experiment
    created: bool
    deliveries: list[Delivery]


def create_experiment(
    session: Session, spec: ExperimentSpec, settings: Settings, idempotency_key: str | None = None
) -> Created:
    """Stores the experiment and its jobs; an existing Idempotency-Key returns the original."""
    spec_hash = spec.spec_hash()
    if idempotency_key is not None:
        existing = session.scalars(select(Experiment).where(Experiment.idempotency_key == idempotency_key)).first()
        if existing is not None:
            if existing.spec_hash != spec_hash:
                raise IdempotencyConflict(idempotency_key)
            return Created(existing, False, [])

    now = utcnow()
    exp = Experiment(
        id=new_experiment_id(),
        name=spec.name,
        spec=spec.model_dump(mode="json"),
        spec_hash=spec_hash,
        idempotency_key=idempotency_key,
        priority=spec.priority,
        job_count=spec.job_count,
        event_seq=0,
        created_at=now,
    )
    session.add(exp)
    session.flush()
    queue = physical_queue(spec.queue(), spec.priority)
    timeout = spec.resources.timeout_s or settings.job_timeout_s
    rows = [job_row(exp.id, run, queue, timeout, settings, now) for run in spec.expand()]
    for start in range(0, len(rows), 1000):
        session.execute(insert(Job), rows[start : start + 1000])
    append_event(session, exp.id, "experiment.created", {"name": exp.name, "job_count": exp.job_count})
    deliveries = [Delivery(r["id"], 1, queue, int(timeout)) for r in rows]
    return Created(exp, True, deliveries)


