"""The store on SQLite and PostgreSQL: migrations, idempotency, the job state machine, events."""

from __future__ import annotations

import math
from datetime import timedelta

import pytest
from sqlalchemy import inspect, select, update

from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import Created, IdempotencyConflict, create_experiment
from service.core import jobs as t
from service.core import queries
from service.core.db import Database, migrate
from service.core.events import events_after
from service.core.fencing import Superseded
from service.core.models import Job, Metric
from service.core.records import write_records
from service.core.types import utcnow


def make_spec(**kw: object) -> ExperimentSpec:
    data: dict[str, object] = {"name": "s", "env": "cartpole", "methods": ["casrl"], "seeds": 3}
    data.update(kw)
    return ExperimentSpec.model_validate(data)


def create(db: Database, settings: Settings, key: str | None = None, **kw: object) -> Created:
    with db.write() as s:
        return create_experiment(s, make_spec(**kw), settings, key)


def record(phase: str, episode: int, cell: str | None = None, value: float = 1.0) -> dict:
    return {"phase": phase, "episode": episode, "cell": cell, "params": {"l": 0.5},
            "metrics": {"return": value, "violation_rate": 0.0, "mse_unsafe": float("nan")}}


def test_migrations_create_the_tables_and_are_rerunnable(database: Database) -> None:
    migrate(database.engine)  # a second upgrade is a no-op
    names = set(inspect(database.engine).get_table_names())
    assert {"experiments", "jobs", "metrics", "episodes", "events", "alembic_version"} <= names
    uniques = {u["name"]: u["column_names"] for u in inspect(database.engine).get_unique_constraints("metrics")}
    assert uniques["uq_metrics_key"] == ["job_id", "phase", "episode", "cell", "name"]


def test_sqlite_runs_in_wal_mode(sqlite_url: str) -> None:
    db = Database.from_url(sqlite_url)
    with db.read() as s:
        assert s.connection().exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"


def test_create_experiment_and_idempotency(database: Database, settings: Settings) -> None:
    first = create(database, settings, key="k1")
    assert first.created and len(first.deliveries) == 3
    again = create(database, settings, key="k1")
    assert not again.created and again.experiment.id == first.experiment.id and again.deliveries == []
    with pytest.raises(IdempotencyConflict):
        create(database, settings, key="k1", seeds=4)
    with database.read() as s:
        jobs, total = queries.list_jobs(s, first.experiment.id)
        assert total == 3 and [j.seed for j in jobs] == [0, 1, 2]
        assert queries.list_experiments(s)[1] == 1
        p = queries.experiment_progress(s, first.experiment.id)
        assert p.counts["queued"] == 3 and p.status == "queued" and p.fraction == 0


def test_replayed_records_write_nothing_twice(database: Database, settings: Settings) -> None:
    exp = create(database, settings).experiment
    job_id = t.job_id_for(exp.id, "cartpole", "casrl", 0)
    batch = [record("eval", 0, "0-0-0"), record("eval", 1, "0-0-1")]
    with database.write() as s:
        assert write_records(s, exp.id, job_id, [record("pretrain", 0)]) == 3
        assert write_records(s, exp.id, job_id, batch) == 6
    with database.write() as s:  # the replay after a crash
        assert write_records(s, exp.id, job_id, batch) == 0
        assert write_records(s, exp.id, job_id, [record("pretrain", 0, value=99.0)]) == 0
    with database.read() as s:
        rows = queries.metrics_for_job(s, job_id)
        assert len(rows) == 9
        keys = {(m.phase, m.episode, m.cell, m.name) for m in rows}
        assert len(keys) == 9
        pre = [m for m in rows if m.phase == "pretrain" and m.name == "return"]
        assert pre[0].value == 1.0  # the first write wins
        assert all(m.value is None for m in rows if m.name == "mse_unsafe")  # NaN -> NULL
        assert [m.phase for m in queries.metrics_for_job(s, job_id, phase="eval")] == ["eval"] * 6
        page = queries.metrics_for_job(s, job_id, after_id=rows[3].id, limit=2)
        assert [m.id for m in page] == [rows[4].id, rows[5].id]
        joined = queries.metrics_for_experiment(s, exp.id, phase="eval", name="return")
        assert [(r.seed, r.cell, r.value) for r in joined] == [(0, "0-0-0", 1.0), (0, "0-0-1", 1.0)]
        eps = queries.episodes_for_experiment(s, exp.id)
        assert len(eps) == 3 and eps[0][6] == {"l": 0.5}
        kinds = [e.kind for e in events_after(s, exp.id)]
        assert kinds == ["experiment.created", "metrics", "metrics"]  # replays add no event


def test_job_lifecycle_and_fencing(database: Database, settings: Settings) -> None:
    exp = create(database, settings).experiment
    jid = t.job_id_for(exp.id, "cartpole", "casrl", 1)
    with database.write() as s:
        assert t.claim(s, jid, 2, "w") is None  # a stale execution
        job = t.claim(s, jid, 1, "w1")
        assert job is not None and job.status == "running"
    with database.write() as s:
        assert t.claim(s, jid, 1, "w2") is None  # nobody claims it twice
        beat = t.heartbeat(s, jid, 1, {"episodes_done": 9, "episodes_total": 4, "current_phase": "adapt", "current_episode": 0})
        assert beat.alive and not beat.cancel
    recs = [{"phase": "adapt", "episode": i, "cell": None, "params": {}, "metrics": {"return": float(i)}} for i in range(2)]
    with database.write() as s:
        write_records(s, exp.id, jid, recs, attempt=1)
    with database.read() as s:
        job = queries.get_job(s, jid)
        # episodes_done counts stored episodes, not what the heartbeat claims
        assert job.episodes_done == 2 and job.current_phase == "adapt" and job.heartbeat_at is not None
        assert queries.experiment_progress(s, exp.id).fraction == pytest.approx(0.5 / 3)
    # the job is declared lost and requeued: the old execution is fenced out
    with database.write() as s:
        d = t.requeue(s, jid, 1, reason="test", lost=True)
        assert d is not None and d.attempt == 2
    with database.write() as s:
        assert not t.heartbeat(s, jid, 1).alive
    for stale in (lambda s: t.finish(s, jid, 1, {"x": 1}), lambda s: write_records(s, exp.id, jid, recs, attempt=1)):
        with pytest.raises(Superseded), database.write() as s:
            stale(s)
    planned = [("adapt", i, "") for i in range(4)]
    with database.write() as s:
        again = t.claim(s, jid, 2, "w2")
        assert again is not None and again.current_phase is None  # the position is the new execution's own
    with pytest.raises(t.Incomplete), database.write() as s:  # finished only when every planned episode is stored
        t.finish(s, jid, 2, {"x": 1}, planned)
    more = [{"phase": "adapt", "episode": i, "cell": None, "params": {}, "metrics": {"return": float(i)}} for i in range(2, 4)]
    with database.write() as s:
        write_records(s, exp.id, jid, more, attempt=2)
        assert t.finish(s, jid, 2, {"x": 1}, planned).status == "finished"
    with database.read() as s:
        job = queries.get_job(s, jid)
        assert job.attempt == 2 and job.lost_count == 1 and job.episodes_done == 4
        assert job.summary["x"] == 1 and job.summary["episodes"] == 4
        assert job.summary["adapt"] == {"episodes": 4, "return": 1.5, "violation_rate": None}  # from the stored rows
        seqs = [e.seq for e in events_after(s, exp.id)]
        assert seqs == list(range(1, len(seqs) + 1))  # gap-free per experiment
        assert [e.payload["status"] for e in events_after(s, exp.id) if e.kind == "job.status"] == [
            "running", "queued", "running", "finished"]
        assert [e.payload.get("new_rows") for e in events_after(s, exp.id) if e.kind == "metrics"] == [2, 2]


def test_stale_heartbeats_are_reaped_until_max_attempts(database: Database, settings: Settings) -> None:
    exp = create(database, settings, seeds=1).experiment
    jid = t.job_id_for(exp.id, "cartpole", "casrl", 0)
    for attempt in range(1, settings.max_attempts + 1):
        with database.write() as s:
            assert t.claim(s, jid, attempt, "w")
            s.execute(update(Job).where(Job.id == jid).values(heartbeat_at=utcnow() - timedelta(seconds=60)))
        with database.read() as s:
            assert t.stale_running(s, 30) == [(jid, attempt)]
        with database.write() as s:
            d = t.requeue(s, jid, attempt, reason="no heartbeat", lost=True)
        if attempt < settings.max_attempts:
            assert d is not None and d.attempt == attempt + 1
    with database.read() as s:
        job = queries.get_job(s, jid)
        assert job.status == "failed" and "max_attempts=3" in job.error and job.lost_count == 3
        assert t.stale_running(s, 30) == []


def test_preemption_does_not_use_up_attempts(database: Database, settings: Settings) -> None:
    exp = create(database, settings, seeds=1).experiment
    jid = t.job_id_for(exp.id, "cartpole", "casrl", 0)
    for attempt in range(1, 6):
        with database.write() as s:
            assert t.claim(s, jid, attempt, "w")
            assert t.requeue(s, jid, attempt, reason="SIGTERM", lost=False).attempt == attempt + 1
    with database.read() as s:
        assert queries.get_job(s, jid).status == "queued"


def test_cancel_and_retry(database: Database, settings: Settings) -> None:
    exp = create(database, settings).experiment
    j0, j1, j2 = (t.job_id_for(exp.id, "cartpole", "casrl", i) for i in range(3))
    with database.write() as s:
        t.claim(s, j0, 1, "w")
        t.claim(s, j1, 1, "w")
        t.fail(s, j1, 1, "FloatingPointError: nan loss", "Traceback ...")
    with database.write() as s:
        dropped = t.cancel_experiment(s, exp.id)
    assert dropped == [(j2, 1)]
    with database.write() as s:
        assert t.heartbeat(s, j0, 1).cancel  # the running job hears about it
        assert t.stop_cancelled(s, j0, 1).status == "cancelled"
    with database.read() as s:
        p = queries.experiment_progress(s, exp.id)
        assert p.counts == {"queued": 0, "running": 0, "finished": 0, "failed": 1, "cancelled": 2}
        assert p.status == "failed" and p.fraction == 1.0
        assert queries.get_job(s, j1).traceback == "Traceback ..."
    with database.write() as s:
        d = t.retry_job(s, j1)
        assert d.attempt == 2
        with pytest.raises(t.InvalidTransition):
            t.retry_job(s, j1)
    with database.read() as s:
        job = queries.get_job(s, j1)
        assert job.status == "queued" and job.error is None and not job.cancel_requested
        by_method = queries.method_progress(s, exp.id)
        assert by_method[("cartpole", "casrl")].counts["queued"] == 1


def test_value_column_keeps_finite_floats_exactly(database: Database, settings: Settings) -> None:
    exp = create(database, settings, seeds=1).experiment
    jid = t.job_id_for(exp.id, "cartpole", "casrl", 0)
    with database.write() as s:
        write_records(s, exp.id, jid, [{"phase": "adapt", "episode": 0, "cell": None, "params": {},
                                         "metrics": {"a": math.pi, "b": -1e-300, "c": float("inf")}}])
    with database.read() as s:
        got = dict(s.execute(select(Metric.name, Metric.value).where(Metric.job_id == jid)).all())
    assert got == {"a": math.pi, "b": -1e-300, "c": None}
