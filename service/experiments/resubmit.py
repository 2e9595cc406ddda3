"""Submitting a spec again runs only what is missing.

**Identity of a job** (``run_key``): the SHA-256 of the canonical JSON of

    {"spec": the job's RunSpec without device and threads, "config": its resolved configuration}

which is the fingerprint the library writes into every checkpoint and checks on
resume.  Two jobs with the same key compute the same thing (same environment, method,
seed, episode budget, preset and overrides, and the same full configuration tree after
presets), so one's checkpoint resumes the other and one's results stand for the other.
Device, threads, queue, timeout and priority choose where and how fast a job runs, not
what it computes, and are left out.  The key is computed when the job is planned, by
the library that answers the submission, and stored in ``jobs.run_key``; a library
change that changes a job's configuration changes its key, so that job runs again.

**A resubmission** (no ``Idempotency-Key`` seen before):

* The *home* is the newest experiment with the same name whose every job's key is one
  of the new spec's keys (the new spec equals it or extends it, e.g. with more seeds).
  In the home: finished jobs are kept; queued and running ones are left to run;
  failed and cancelled ones are retried (a fresh attempt that resumes from the last
  checkpoint, on the new spec's queue and device); jobs the spec adds are created.
  Nothing else is enqueued.  The home's spec becomes the new spec.
* Without a home a new experiment is created, and each of its jobs whose key matches a
  *finished* job elsewhere is filled from that job (metric and episode rows copied,
  state finished) instead of running again.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

from sqlalchemy import func, insert, literal, select, update
from sqlalchemy.orm import Session

from casrl.spec import RunSpec
from service.core import jobs as transitions
from service.core.contract import resolved_config, run_key
from service.core.events import append_event, append_events
from service.core.models import Episode, Experiment, Job, Metric
from service.core.queue import Delivery, physical_queue
from service.core.settings import Settings
from service.core.types import utcnow
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment

_CHUNK = 500


# ----------------------------------------------------------------------------- identity
def keyed_plans(spec: ExperimentSpec) -> list[tuple[RunSpec, str]]:
    return [(run, run_key(run)) for run in spec.expand()]


# ----------------------------------------------------------------------------- outcome
@dataclass
class Outcome:
    experiment: Experiment
    created: bool
    deliveries: list[Delivery]
    #: kept (finished), resumed (failed/cancelled, retried), added (new jobs), in_flight
    #: (queued/running, left alone), adopted (filled from a finished job elsewhere)
    reuse: dict[str, int] = field(default_factory=dict)


def submit(session: Session, spec: ExperimentSpec, settings: Settings, idempotency_key: str | None = None) -> Outcome:
    """Store a submission, reusing finished work; returns what to enqueue."""
    if idempotency_key is not None:
        seen = session.scalar(select(Experiment.id).where(Experiment.idempotency_key == idempotency_key))
        if seen is not None:  # the original (or a 409): the store's own rule
            created = create_experiment(session, spec, settings, idempotency_key)
            return Outcome(created.experiment, False, [])
    keyed = keyed_plans(spec)
    home = find_home(session, spec.name, [k for _, k in keyed])
    if home is not None:
        return top_up(session, home, spec, keyed, settings)
    created = create_experiment(session, spec, settings, idempotency_key)
    exp = created.experiment
    ids = {(p.env, p.method, p.seed): transitions.job_id_for(exp.id, p.env, p.method, p.seed) for p, _ in keyed}
    session.execute(update(Job), [{"id": ids[(p.env, p.method, p.seed)], "run_key": k} for p, k in keyed])
    adopted = adopt_finished(session, exp.id, [(ids[(p.env, p.method, p.seed)], k) for p, k in keyed])
    deliveries = [d for d in created.deliveries if d.job_id not in adopted]
    return Outcome(exp, True, deliveries, {"added": len(deliveries), "adopted": len(adopted)})


# ----------------------------------------------------------------------------- the home experiment
def _chunks(items: list[str]) -> Iterable[list[str]]:
    for start in range(0, len(items), _CHUNK):
        yield items[start : start + _CHUNK]


def find_home(session: Session, name: str, keys: list[str]) -> Experiment | None:
    """The newest experiment named ``name`` all of whose jobs' keys are among ``keys``."""
    wanted = set(keys)
    candidates: set[str] = set()
    for part in _chunks(sorted(wanted)):
        candidates.update(
            session.scalars(
                select(Job.experiment_id)
                .join(Experiment, Experiment.id == Job.experiment_id)
                .where(Job.run_key.in_(part), Experiment.name == name)
                .distinct()
            )
        )
    best: Experiment | None = None
    for exp_id in candidates:
        own = session.scalars(select(Job.run_key).where(Job.experiment_id == exp_id)).all()
        if not own or any(k is None or k not in wanted for k in own):
            continue
        exp = session.get(Experiment, exp_id)
        if exp is not None and (best is None or (exp.created_at, exp.id) > (best.created_at, best.id)):
            best = exp
    return best


def top_up(
    session: Session, exp: Experiment, spec: ExperimentSpec, keyed: list[tuple[RunSpec, str]], settings: Settings
) -> Outcome:
    """Run in ``exp`` only what ``spec`` needs and ``exp`` has not finished or started."""
    queue = physical_queue(spec.queue(), spec.priority)
    timeout = int(spec.resources.timeout_s or settings.job_timeout_s)
    existing = {(j.env, j.method, j.seed): j for j in session.scalars(select(Job).where(Job.experiment_id == exp.id))}
    counts = {"kept": 0, "resumed": 0, "added": 0, "in_flight": 0}
    deliveries: list[Delivery] = []
    new_rows = []
    for plan, key in keyed:
        job = existing.get((plan.env, plan.method, plan.seed))
        if job is None:
            row = transitions.job_row(exp.id, plan, queue, timeout, settings, run_key=key)
            new_rows.append(row)
            deliveries.append(Delivery(row["id"], 1, queue, timeout))
            counts["added"] += 1
        elif job.status == "finished":
            counts["kept"] += 1
        elif job.status in ("queued", "running"):
            counts["in_flight"] += 1
        else:  # failed or cancelled: resume from the last checkpoint, where the new spec says
            session.execute(
                update(Job)
                .where(Job.id == job.id)
                .values(queue=queue, timeout_s=timeout, run_spec=plan.model_dump(mode="json"), config=resolved_config(plan))
            )
            try:
                deliveries.append(transitions.retry_job(session, job.id))
                counts["resumed"] += 1
            except transitions.InvalidTransition:  # a concurrent resubmission got there first
                counts["in_flight"] += 1
    for start in range(0, len(new_rows), 1000):
        session.execute(insert(Job), new_rows[start : start + 1000])
    if spec.spec_hash() != exp.spec_hash or new_rows:
        total = session.scalar(select(func.count()).select_from(Job).where(Job.experiment_id == exp.id)) or 0
        session.execute(
            update(Experiment)
            .where(Experiment.id == exp.id)
            .values(spec=spec.model_dump(mode="json"), spec_hash=spec.spec_hash(), job_count=int(total), priority=spec.priority)
        )
    append_event(session, exp.id, "experiment.resubmitted", dict(counts))
    session.expire_all()
    home = session.get(Experiment, exp.id)
    assert home is not None
    return Outcome(home, False, deliveries, counts)


# ----------------------------------------------------------------------------- reuse across experiments
def adopt_finished(session: Session, experiment_id: str, targets: list[tuple[str, str]]) -> set[str]:
    """Fill each (target job, key) from a finished job with that key in another experiment.

    The target becomes finished with the source's summary and a copy of its metric and
    episode rows (copied inside the database, INSERT ... SELECT).  Returns the filled ids.
    """
    by_key = dict((k, jid) for jid, k in targets)
    sources: dict[str, Job] = {}
    for part in _chunks(sorted(by_key)):
        for job in session.scalars(
            select(Job)
            .where(Job.run_key.in_(part), Job.status == "finished", Job.experiment_id != experiment_id)
            .order_by(Job.finished_at.desc())
        ):
            sources.setdefault(job.run_key or "", job)
    filled: set[str] = set()
    events = []
    for key, src in sources.items():
        target = by_key[key]
        session.execute(
            update(Job)
            .where(Job.id == target, Job.status == "queued")
            .values(
                status="finished",
                summary=src.summary,
                episodes_done=src.episodes_done,
                episodes_total=src.episodes_total,
                current_phase=src.current_phase,
                current_episode=src.current_episode,
                started_at=src.started_at,
                finished_at=src.finished_at,
                updated_at=utcnow(),
            )
        )
        copy_rows(session, src.id, target)
        filled.add(target)
        events.append((target, "job.status", {"status": "finished", "attempt": 1, "reason": f"results of {src.id} (same run key)"}))
    append_events(session, experiment_id, events)
    return filled


def copy_rows(session: Session, source_job: str, target_job: str) -> None:
    """A job's metric and episode rows under another job id, copied by the database."""
    m_cols = ["phase", "episode", "cell", "name", "value"]
    session.execute(
        insert(Metric).from_select(
            ["job_id", *m_cols],
            select(literal(target_job), *(getattr(Metric, c) for c in m_cols)).where(Metric.job_id == source_job),
        )
    )
    e_cols = ["phase", "episode", "cell", "params", "created_at"]
    session.execute(
        insert(Episode).from_select(
            ["job_id", *e_cols],
            select(literal(target_job), *(getattr(Episode, c) for c in e_cols)).where(Episode.job_id == source_job),
        )
    )


__all__ = ["Outcome", "adopt_finished", "find_home", "keyed_plans", "run_key", "submit", "top_up"]
