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

Outages are pauses, not endings.  Every database step of the horse (reading and claiming
the row, the metric batches, the coverage reads, every state transition) is retried with
backoff for up to ``CASRL_DB_OUTAGE_S``, and checkpoint saves for up to
``CASRL_ARTIFACT_OUTAGE_S`` when the artifact store cannot be written (full, read-only).
Meanwhile the horse pulses in Redis, so no reaper takes the job from it.  A claim that
cannot be written within the bound is not dropped silently: it is logged with its
reason, the row stays queued, and the reaper redelivers it once the database can be
written.
"""

from __future__ import annotations

import inspect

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
from service.core.pretrain_cache import ArtifactPretrainCache
from service.core.checkpoints import CoveredCheckpoints, FsspecCheckpointStore, event_recorder
from service.core.db import Database, describe, patiently, transient
from service.core.fencing import Superseded, is_current
from service.core.identity import load_identity, redact
from service.core.queue import JobQueue, connect
from service.core.records import EpisodeKey, stored_episode_keys
from service.core.settings import Settings, get_settings
from workers import signals
from workers.heartbeat import Heartbeat, Pulse, StopFlag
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


def store_outage(exc: BaseException) -> bool:
    """An artifact store that cannot be written now (full, read-only, unreachable), not a bug.

    ``FileNotFoundError`` is left out: the checkpoint directory is made by the save itself,
    so a missing path is not something waiting would cure.
    """
    return isinstance(exc, OSError) and not isinstance(exc, FileNotFoundError)


class PatientCheckpoints(CoveredCheckpoints):
    """Covered, fenced checkpoints whose saves wait out an artifact store that cannot be written.

    A full or read-only store used to fail the job at its next checkpoint.  The save is
    retried with backoff for up to ``outage_s``; the run waits inside ``save()``.  A cancel
    or a preemption that arrives meanwhile ends the wait (``RunStopped``): the job's rows
    are stored, and a resumed run replays from the newest checkpoint the store covers.
    """

    def __init__(self, *args: Any, outage_s: float, stop: StopFlag, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.outage_s = outage_s
        self.stop = stop

    def save(self, episode: int, blob: bytes) -> None:
        try:
            patiently(lambda: CoveredCheckpoints.save(self, episode, blob), within_s=self.outage_s,
                      what=f"checkpoint {episode} of {self.inner.job_id} (artifact store)", retry_on=store_outage,
                      logger=log, max_wait_s=10.0, give_up=self.stop)
        except OSError as exc:
            if self.stop():
                raise RunStopped(f"stopped while the artifact store could not be written: {describe(exc)}") from exc
            raise


def run_job(job_id: str, attempt: int) -> dict[str, Any]:
    settings = get_settings()
    db = Database.from_url(settings.resolved_database_url)  # this process's own engine
    artifact_url = settings.resolved_artifact_url
    outage = settings.db_outage_s
    planned: list[EpisodeKey] | None = None
    plan_error: BaseException | None = None

    def read_row() -> tuple[Any, dict[str, Any] | None, dict[str, Any] | None, str]:
        with db.read() as session:
            row = queries.get_job(session, job_id)
            run_spec = dict(row.run_spec) if row is not None else None
            config = dict(row.config) if row is not None and row.config is not None else None
        return row, run_spec, config, load_identity(db).namespace

    row, run_spec, config, namespace = patiently(read_row, within_s=outage, what=f"job {job_id}: reading its row",
                                                 logger=log)
    if row is None:
        # never ack silently: a job id this database does not know is a misrouted delivery
        raise LookupError(f"job {job_id} is not in this worker's database {redact(settings.resolved_database_url)}")
    try:
        planned = planned_episodes(build_run_spec(run_spec, settings), config)
    except Exception as exc:  # noqa: BLE001 - recorded as the job's failure once it is claimed
        plan_error = exc

    def claim() -> tuple[str, dict[str, Any]] | None:
        with db.write() as session:
            job = transitions.claim(
                session, job_id, attempt, worker_name(), worker_pid=os.getpid(), artifact_url=artifact_url,
                episodes_total=len(planned) if planned is not None else None,
            )
            if job is None:  # a retried claim whose first commit landed but whose answer was lost
                mine = queries.get_job(session, job_id)
                if mine is not None and (mine.attempt, mine.status, mine.worker_pid) == (attempt, "running", os.getpid()):
                    job = mine
            return None if job is None else (job.experiment_id, dict(job.run_spec))

    try:
        claimed = patiently(claim, within_s=outage, what=f"job {job_id} attempt {attempt}: claiming its row", logger=log)
    except Exception as exc:
        if transient(exc):
            log.error("job %s attempt %s: its row could not be claimed within %.0fs (%s): the database cannot be "
                      "written. The row stays queued; the reaper redelivers the job once the database can be "
                      "written again.", job_id, attempt, outage, describe(exc))
        raise
    if claimed is None:
        log.info("job %s attempt %s is stale or cancelled: skipped", job_id, attempt)
        return {"skipped": True}
    experiment_id, run_spec = claimed

    if signal.getsignal(signal.SIGTERM) is not signals.on_sigterm:
        signals.install_horse_handlers()  # run outside CasrlWorker (e.g. a plain rq worker)
    stop = StopFlag()
    pulse = Pulse(connect(settings.redis_url, socket_timeout=5.0), namespace, job_id, attempt, settings.heartbeat_s,
                  settings.reaper_timeout_s)
    pulse.start()
    beat = Heartbeat(db, job_id, attempt, stop, settings.heartbeat_s, settings.control_poll_s)
    beat.start()
    try:
        return _execute(db, settings, job_id, attempt, experiment_id, run_spec, planned, plan_error, stop, beat)
    finally:
        beat.halt()
        pulse.halt()


def _execute(
    db: Database, settings: Settings, job_id: str, attempt: int, experiment_id: str, run_spec: dict[str, Any],
    planned: list[EpisodeKey] | None, plan_error: BaseException | None, stop: StopFlag, beat: Heartbeat,
) -> dict[str, Any]:
    """The claimed execution, from the run to its recorded ending."""
    outage = settings.db_outage_s
    try:
        if plan_error is not None:
            raise plan_error
        assert planned is not None
        spec = build_run_spec(run_spec, settings)
        _set_threads(spec.threads)
        sink = DbMetricsSink(db, experiment_id, job_id, outage_s=outage, attempt=attempt)
        store = PatientCheckpoints(
            FsspecCheckpointStore(open_store(settings.resolved_artifact_url, settings.artifact_options), job_id),
            planned,
            stored=lambda: _stored(db, job_id, outage),
            current=lambda: _current(db, job_id, attempt, outage),
            on_set_aside=event_recorder(db, experiment_id, job_id, attempt),
            outage_s=settings.artifact_outage_s,
            stop=stop,
        )
        runner = load_runner(settings.runner)
        extra: dict[str, Any] = {}
        if settings.pretrain_cache and "pretrain_cache" in inspect.signature(runner).parameters:
            # the stored summary names the entry the job started from (pretrain_cache: key, hit)
            extra["pretrain_cache"] = ArtifactPretrainCache(open_store(settings.resolved_artifact_url, settings.artifact_options))
        summary = runner(spec, sink, store, resume=True, should_stop=stop, on_episode=beat.on_episode, **extra)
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
        tb = traceback.format_exc()
        _write(db, outage, f"job {job_id}: recording its failure",
               lambda session: transitions.fail(session, job_id, attempt, error, tb))
        log.error("job %s failed: %s", job_id, error)
        raise
    beat.halt()
    try:
        beat.beat()  # the final progress
    except Exception:  # noqa: BLE001 - finishing matters more than the last progress number
        log.warning("final heartbeat failed", exc_info=True)
    try:
        _write(db, outage, f"job {job_id}: finishing",
               lambda session: transitions.finish(session, job_id, attempt, _json_safe(summary), planned))
    except Superseded:
        return _stopped(db, settings, job_id, attempt, "superseded")
    except transitions.Incomplete as exc:
        # the run believes it is done but rows are missing: run again from a covered checkpoint
        log.error("job %s attempt %s: %s; requeueing to re-emit them", job_id, attempt, exc)
        return _requeue(db, settings, job_id, attempt, f"incomplete: {exc}", lost=True)
    return {"job_id": job_id, "attempt": attempt, "status": "finished"}


def _write(db: Database, outage_s: float, what: str, step: Callable[[Any], Any]) -> Any:
    """``step(session)`` in one write transaction, retried across a database outage of up to ``outage_s``.

    A transition retried after a commit whose answer was lost finds the row already
    moved and changes nothing (every transition is a conditional UPDATE).
    """

    def once() -> Any:
        with db.write() as session:
            return step(session)

    return patiently(once, within_s=outage_s, what=what, logger=log)


def _stored(db: Database, job_id: str, outage_s: float = 300.0) -> set[EpisodeKey]:
    def once() -> set[EpisodeKey]:
        with db.read() as session:
            return stored_episode_keys(session, job_id)

    return patiently(once, within_s=outage_s, what=f"job {job_id}: reading its stored episodes", logger=log)


def _current(db: Database, job_id: str, attempt: int, outage_s: float = 300.0) -> bool:
    def once() -> bool:
        with db.read() as session:
            return is_current(session, job_id, attempt)

    return patiently(once, within_s=outage_s, what=f"job {job_id}: checking its fence", logger=log)


def _requeue(db: Database, settings: Settings, job_id: str, attempt: int, reason: str, lost: bool) -> dict[str, Any]:
    delivery = _write(db, settings.db_outage_s, f"job {job_id}: requeueing",
                      lambda session: transitions.requeue(session, job_id, attempt, reason=reason, lost=lost))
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
        _write(db, settings.db_outage_s, f"job {job_id}: recording its cancel",
               lambda session: transitions.stop_cancelled(session, job_id, attempt))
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
