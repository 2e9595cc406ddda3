"""The RQ job: one (experiment, env, method, seed) run, executed in a forked work-horse.

The RQ payload is only ``(job_id, attempt)``; the database row says what to run.  The
job claims its row (queued -> running for exactly this attempt), beats, runs the library
with a database sink and an fsspec checkpoint store, and resumes from the latest
checkpoint when it is a re-run.  Every ending is recorded in the row:

* finished: the summary;
* an exception or a NaN loss: failed, with the error and traceback;
* cancel requested: cancelled, keeping every finished episode;
* SIGTERM (preemption): requeued with the next attempt: the last finished episode is
  already checkpointed, so nothing is lost;
* superseded (a reaper declared this execution lost, or the supervisor released it when
  its worker died): stop and write nothing; every write is fenced on the attempt anyway;
* the run returned but the store lacks planned episodes: requeued (counted as a loss),
  and the next execution resumes from the newest checkpoint the store covers.
"""

from __future__ import annotations

import importlib
import logging
import os
import signal
import socket
import traceback
from collections.abc import Callable
from typing import Any

from casrl.run import RunStopped
from service.core import jobs as transitions
from service.core import queries
from service.core.artifacts import open_store
from service.core.checkpoints import CoveredCheckpoints, FsspecCheckpointStore
from service.core.db import Database
from service.core.fencing import Superseded, is_current
from service.core.identity import redact
from service.core.queue import JobQueue
from service.core.records import EpisodeKey, stored_episode_keys
from service.core.settings import Settings, get_settings
from workers import signals
from workers.heartbeat import Heartbeat, StopFlag
from workers.plan import planned_episodes
from workers.sink import DbMetricsSink

log = logging.getLogger(__name__)


def load_runner(spec: str) -> Callable[..., dict[str, Any]]:
    """``module:function``; the library's ``casrl:run`` unless settings say otherwise."""
    module, _, name = spec.partition(":")
    return getattr(importlib.import_module(module), name or "run")


def build_run_spec(run_spec: dict[str, Any], settings: Settings) -> Any:
    from casrl.spec import RunSpec

    data = dict(run_spec)  # "auto" devices are resolved by the library, here in the horse
    if data.get("threads") is None:
        data["threads"] = settings.worker_threads
    return RunSpec(**data)


def _set_threads(threads: int | None) -> None:
    if threads:
        import torch

        torch.set_num_threads(int(threads))


def worker_name() -> str:
    """The worker's name (``casrl worker --name``; the worker exports it), else host:pid."""
    return os.environ.get("CASRL_WORKER_NAME") or os.environ.get("RQ_WORKER_ID") or f"{socket.gethostname()}:{os.getpid()}"


def run_job(job_id: str, attempt: int) -> dict[str, Any]:
    settings = get_settings()
    db = Database.from_url(settings.resolved_database_url)  # this process's own engine
    artifact_url = settings.resolved_artifact_url
    planned: list[EpisodeKey] | None = None
    plan_error: BaseException | None = None
    with db.read() as session:
        row = queries.get_job(session, job_id)
        run_spec = dict(row.run_spec) if row is not None else None
        config = dict(row.config) if row is not None and row.config is not None else None
    if row is None:
        # never ack silently: a job id this database does not know is a misrouted delivery
        raise LookupError(f"job {job_id} is not in this worker's database {redact(settings.resolved_database_url)}")
    try:
        planned = planned_episodes(build_run_spec(run_spec, settings), config)
    except Exception as exc:  # noqa: BLE001 - recorded as the job's failure once it is claimed
        plan_error = exc
    with db.write() as session:
        job = transitions.claim(
            session, job_id, attempt, worker_name(), worker_pid=os.getpid(), artifact_url=artifact_url,
            episodes_total=len(planned) if planned is not None else None,
        )
        if job is None:
            log.info("job %s attempt %s is stale or cancelled: skipped", job_id, attempt)
            return {"skipped": True}
        experiment_id, run_spec = job.experiment_id, dict(job.run_spec)

    if signal.getsignal(signal.SIGTERM) is not signals.on_sigterm:
        signals.install_horse_handlers()  # run outside CasrlWorker (e.g. a plain rq worker)
    stop = StopFlag()
    beat = Heartbeat(db, job_id, attempt, stop, settings.heartbeat_s, settings.control_poll_s)
    beat.start()
    try:
        if plan_error is not None:
            raise plan_error
        assert planned is not None
        spec = build_run_spec(run_spec, settings)
        _set_threads(spec.threads)
        sink = DbMetricsSink(db, experiment_id, job_id, attempt=attempt)
        store = CoveredCheckpoints(
            FsspecCheckpointStore(open_store(artifact_url, settings.artifact_options), job_id),
            planned,
            stored=lambda: _stored(db, job_id),
            current=lambda: _current(db, job_id, attempt),
        )
        runner = load_runner(settings.runner)
        summary = runner(spec, sink, store, resume=True, should_stop=stop, on_episode=beat.on_episode)
    except RunStopped:
        beat.halt()
        return _stopped(db, settings, job_id, attempt, stop.reason or "stopped")
    except Superseded:
        beat.halt()
        return _stopped(db, settings, job_id, attempt, "superseded")
    except BaseException as exc:  # noqa: BLE001 - every failure is recorded, then re-raised for RQ
        beat.halt()
        if stop() and isinstance(exc, (SystemExit, KeyboardInterrupt)):
            return _stopped(db, settings, job_id, attempt, stop.reason or "stopped")
        error = f"{type(exc).__name__}: {exc}"
        with db.write() as session:
            transitions.fail(session, job_id, attempt, error, traceback.format_exc())
        log.error("job %s failed: %s", job_id, error)
        raise
    beat.halt()
    try:
        beat.beat()  # the final progress
    except Exception:  # noqa: BLE001 - finishing matters more than the last progress number
        log.warning("final heartbeat failed", exc_info=True)
    try:
        with db.write() as session:
            transitions.finish(session, job_id, attempt, _json_safe(summary), planned)
    except Superseded:
        return _stopped(db, settings, job_id, attempt, "superseded")
    except transitions.Incomplete as exc:
        # the run believes it is done but rows are missing: run again from a covered checkpoint
        log.error("job %s attempt %s: %s; requeueing to re-emit them", job_id, attempt, exc)
        return _requeue(db, settings, job_id, attempt, f"incomplete: {exc}", lost=True)
    return {"job_id": job_id, "attempt": attempt, "status": "finished"}


def _stored(db: Database, job_id: str) -> set[EpisodeKey]:
    with db.read() as session:
        return stored_episode_keys(session, job_id)


def _current(db: Database, job_id: str, attempt: int) -> bool:
    with db.read() as session:
        return is_current(session, job_id, attempt)


def _requeue(db: Database, settings: Settings, job_id: str, attempt: int, reason: str, lost: bool) -> dict[str, Any]:
    with db.write() as session:
        delivery = transitions.requeue(session, job_id, attempt, reason=reason, lost=lost)
    if delivery is not None:
        try:
            JobQueue.from_settings(settings).enqueue([delivery])
        except Exception:  # noqa: BLE001 - the reaper redelivers a queued job Redis lost
            log.warning("requeue of %s could not reach Redis; the reaper will redeliver it", job_id, exc_info=True)
    return {"job_id": job_id, "attempt": attempt, "status": "requeued"}


def _stopped(db: Database, settings: Settings, job_id: str, attempt: int, reason: str) -> dict[str, Any]:
    if reason == "superseded":
        log.warning("job %s attempt %s was superseded; stopping without writing", job_id, attempt)
        return {"job_id": job_id, "attempt": attempt, "status": "superseded"}
    if reason == "cancel":
        with db.write() as session:
            transitions.stop_cancelled(session, job_id, attempt)
        return {"job_id": job_id, "attempt": attempt, "status": "cancelled"}
    return _requeue(db, settings, job_id, attempt, "preempted (SIGTERM)", lost=False)


def _json_safe(value: Any) -> Any:
    """The run summary as JSON: non-finite floats become None, unknown objects strings."""
    import math

    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, bool) or value is None or isinstance(value, (int, str)):
        return value
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    try:
        f = float(value)
        return f if math.isfinite(f) else None
    except (TypeError, ValueError):
        return str(value)
