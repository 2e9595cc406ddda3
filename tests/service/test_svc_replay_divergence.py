"""A retry whose replay parts from the stored record mends it: one run's history, nothing lost.

The incident: a job cancelled at episode 39 on one host, with no checkpoint, was retried
on another host whose math kernels round differently.  The retry replayed episodes 0-38
with other values, the first-write-wins rows dropped them, and the record became run 1
up to 38 and run 2 from 39 on.

"Another host" is simulated by writing through the worker's own sink
(``workers/sink.DbMetricsSink`` -> ``records.write_records``, fenced on the attempt) with
other values for a later attempt.  Real Redis, real SQLite and PostgreSQL, a real API.
"""

from __future__ import annotations

import json
import math
import random
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select

from casrl.spec import RunSpec
from service.core import jobs as t
from service.core import queries
from service.core.db import Database, migrate
from service.core.events import events_after
from service.core.fencing import Superseded
from service.core.mending import DIVERGED_EVENT, schedule_position
from service.core.models import Episode, Job, Metric, SupersededEpisode, SupersededMetric
from service.core.records import stored_summary
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.results.cache import ExperimentFrame, MetricCache
from service.results.curves import curves
from service.results.transfer import export_experiment, import_export
from test_svc_sse import Server, read_events
from workers.plan import planned_episodes
from workers.sink import DbMetricsSink

pytestmark = pytest.mark.timeout(120)

#: 3 pre-training, 6 adaptive and 8 evaluation episodes (a 2x2x2 grid): 17 in all
SPEC = {
    "name": "divergence", "env": "cartpole", "methods": ["casrl"], "seeds": 1, "episodes": 6, "grid": {"size": 2},
    "overrides": {"env.episode_steps": 10, "pretrain.random_episodes": 2, "pretrain.mpc_episodes": 1},
}
STOP = 12  # attempt 1 stored the first 12 planned episodes (through eval 2), then was cancelled
DIVERGE = 5  # attempt 2's trajectory parts from attempt 1's at the 6th planned episode (adapt 2)


# ----------------------------------------------------------------------------- the job and its two hosts
def make_job(database: Database, settings: Settings) -> tuple[str, str, list[tuple[str, int, str]]]:
    """(experiment id, job id, the job's schedule as stored keys, from the library)."""
    with database.write() as s:
        created = create_experiment(s, ExperimentSpec.model_validate(SPEC), settings)
    job_id = created.deliveries[0].job_id
    with database.read() as s:
        job = s.get(Job, job_id)
        planned = planned_episodes(RunSpec.model_validate(job.run_spec), job.config)
    return created.experiment.id, job_id, planned


def record(key: tuple[str, int, str], position: int, parted: bool) -> dict[str, Any]:
    """The episode at ``position`` as a host computes it; ``parted``: on the host whose trajectory parted.

    Timing metrics differ on every write, as they do between any two runs; mse_unsafe is
    NaN throughout (stored as NULL: NULL equals NULL).
    """
    phase, episode, cell = key
    shift = 0.5 if parted and position >= DIVERGE else 0.0
    return {
        "phase": phase, "episode": episode, "cell": cell or None, "params": {"l": 0.6},
        "metrics": {
            "return": 10.0 * position + 1.0 + shift, "violation_rate": position / 100 + shift / 10,
            "mse_safe": 0.01 * (position + 1) + shift, "mse_unsafe": float("nan"), "steps": 10.0,
            "planning_ms": random.uniform(1, 9), "wall_s": random.uniform(0.1, 0.9),
        },
    }


def sink(database: Database, exp_id: str, job_id: str, attempt: int) -> DbMetricsSink:
    """The worker's own sink for this execution: every batch fenced on ``attempt``."""
    return DbMetricsSink(database, exp_id, job_id, outage_s=5.0, attempt=attempt)


def first_attempt_stops(database: Database, exp_id: str, job_id: str, planned: list, episodes: int = STOP) -> None:
    """Attempt 1 on host A: claims, stores ``episodes`` planned episodes one batch each, is cancelled, no checkpoint."""
    with database.write() as s:
        assert t.claim(s, job_id, 1, "host-a") is not None
    out = sink(database, exp_id, job_id, 1)
    for i in range(episodes):
        out.write([record(planned[i], i, parted=False)])
    with database.write() as s:
        t.cancel_job(s, job_id)
        assert t.stop_cancelled(s, job_id, 1) is not None


def retry(database: Database, job_id: str, worker: str = "host-b") -> int:
    """``POST /jobs/{id}/retry`` and a worker claiming it; returns the new attempt."""
    with database.write() as s:
        attempt = t.retry_job(s, job_id).attempt
        assert t.claim(s, job_id, attempt, worker) is not None
    return attempt


def live(database: Database, job_id: str) -> dict[tuple[str, int, str, str], tuple[float | None, int | None]]:
    """The job's stored metric rows: key -> (value, the attempt that wrote it)."""
    with database.read() as s:
        rows = s.execute(select(Metric.phase, Metric.episode, Metric.cell, Metric.name, Metric.value, Metric.attempt)
                         .where(Metric.job_id == job_id)).all()
    return {(r[0], r[1], r[2], r[3]): (r[4], r[5]) for r in rows}


def archive(database: Database, job_id: str) -> list[tuple]:
    with database.read() as s:
        return s.execute(select(SupersededMetric.phase, SupersededMetric.episode, SupersededMetric.cell, SupersededMetric.name,
                                SupersededMetric.value, SupersededMetric.attempt, SupersededMetric.superseded_by,
                                SupersededMetric.mend_id).where(SupersededMetric.job_id == job_id)).all()


def diverged_events(database: Database, exp_id: str) -> list[Any]:
    with database.read() as s:
        return [e for e in events_after(s, exp_id, 0, limit=10_000) if e.kind == DIVERGED_EVENT]


def same(a: float | None, b: float | None) -> bool:
    return a == b or (a is None and b is None)


# ----------------------------------------------------------------------------- the schedule order
def test_schedule_order_is_the_phase_then_the_index_and_the_cell_never_decides(database: Database, settings: Settings) -> None:
    """What "from episode k on" means: the library's schedule, which (phase rank, index) sorts exactly."""
    _, _, planned = make_job(database, settings)
    assert [k[0] for k in planned] == ["pretrain"] * 3 + ["adapt"] * 6 + ["eval"] * 8
    positions = [schedule_position(p, e) for p, e, _ in planned]
    assert positions == sorted(positions) and len(set(positions)) == len(positions)
    many = ExperimentSpec.model_validate({**SPEC, "grid": {"size": 2, "episodes_per_cell": 2}, "methods": ["pets", "casrl-no-pretrain"]})
    for run in many.expand():
        keys = planned_episodes(run)
        assert [schedule_position(p, e) for p, e, _ in keys] == sorted({schedule_position(p, e) for p, e, _ in keys})


# ----------------------------------------------------------------------------- the same values: nothing changes
def test_an_identical_replay_changes_nothing_and_records_no_event(database: Database, settings: Settings) -> None:
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    before = live(database, job_id)
    with database.read() as s:
        ids_before = sorted(s.scalars(select(Metric.id).where(Metric.job_id == job_id)))
    attempt = retry(database, job_id, worker="host-a-again")
    out = sink(database, exp_id, job_id, attempt)
    for i, key in enumerate(planned):  # a replay from the start: same values, other timings
        out.write([record(key, i, parted=False)])
    after = live(database, job_id)
    for key, (value, writer) in before.items():
        assert after[key] == (value, writer) and writer == 1  # the first write kept, timings included
    assert all(after[k][1] == attempt for k in after if k not in before)
    with database.read() as s:
        assert sorted(s.scalars(select(Metric.id).where(Metric.job_id == job_id)))[: len(ids_before)] == ids_before
        assert s.get(Job, job_id).superseded_rows == 0
        assert int(s.scalar(select(func.count()).select_from(SupersededEpisode)) or 0) == 0
    assert archive(database, job_id) == [] and diverged_events(database, exp_id) == []
    with database.write() as s:
        done = t.finish(s, job_id, attempt, {}, planned)
        assert done is not None and "record_mended" not in done.summary and done.episodes_done == len(planned)


# ----------------------------------------------------------------------------- a parted replay: the record is mended
@pytest.fixture
def server(settings: Settings) -> Iterator[Server]:
    srv = Server(settings)
    yield srv
    srv.stop()


def _api_curve(url: str, exp_id: str, phase: str, metric: str = "return") -> list[float | None]:
    with httpx.Client(base_url=url, timeout=20) as http:
        r = http.get(f"/experiments/{exp_id}/curves", params={"metric": metric, "phase": phase})
        assert r.status_code == 200, r.text
        return r.json()["methods"][0]["mean"]


def test_a_parted_replay_moves_the_first_runs_rows_to_the_archive(database: Database, settings: Settings, server: Server) -> None:
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    run1 = live(database, job_id)
    # the API's cache holds attempt 1's values before the retry
    assert _api_curve(server.url, exp_id, "adapt")[2] == 10.0 * DIVERGE + 1.0
    assert _api_curve(server.url, exp_id, "eval")[:3] == [91.0, 101.0, 111.0]

    attempt = retry(database, job_id)
    out = sink(database, exp_id, job_id, attempt)
    for i in range(DIVERGE):  # equal to what is stored: nothing changes
        out.write([record(planned[i], i, parted=True)])
    assert live(database, job_id) == run1 and diverged_events(database, exp_id) == []
    out.write([record(planned[DIVERGE], DIVERGE, parted=True)])  # the first episode that differs

    # every stored row from the divergence point on is attempt 2's; attempt 1's are in the archive
    rows = live(database, job_id)
    k = schedule_position(*planned[DIVERGE][:2])
    assert {(p, e) for p, e, _c, _n in rows} == {planned[i][:2] for i in range(DIVERGE + 1)}
    assert all(w == (attempt if schedule_position(p, e) >= k else 1) for (p, e, _c, _n), (_v, w) in rows.items())
    moved = archive(database, job_id)
    want = {key: v for key, (v, _w) in run1.items() if schedule_position(key[0], key[1]) >= k}
    assert {r[:4]: r[4] for r in moved} == want and len(moved) == len(want) == (STOP - DIVERGE) * 7
    assert {(r[5], r[6]) for r in moved} == {(1, attempt)} and len({r[7] for r in moved}) == 1
    with database.read() as s:
        job = s.get(Job, job_id)
        assert job.episodes_done == DIVERGE + 1 == int(s.scalar(select(func.count()).select_from(Episode).where(Episode.job_id == job_id)))
        assert job.superseded_rows == len(moved)
        assert int(s.scalar(select(func.count()).select_from(SupersededEpisode).where(SupersededEpisode.job_id == job_id))) == STOP - DIVERGE
    (event,) = diverged_events(database, exp_id)
    assert event.job_id == job_id and event.payload["phase"] == "adapt" and event.payload["episode"] == 2
    assert event.payload["attempt"] == attempt and event.payload["replaced_attempts"] == [1]
    assert event.payload["metric_rows_archived"] == len(moved) and event.payload["episode_rows_archived"] == STOP - DIVERGE
    assert event.payload["metric"] == "mse_safe" and event.payload["stored"] == pytest.approx(0.06)  # adapt 2, by name order

    # the rest of the run: new rows, one mend only
    for i in range(DIVERGE + 1, len(planned) - 4):
        out.write([record(planned[i], i, parted=True)])
    out.write([record(planned[i], i, parted=True) for i in range(len(planned) - 4, len(planned))])  # a lockstep group
    assert len(diverged_events(database, exp_id)) == 1
    with database.write() as s:
        done = t.finish(s, job_id, attempt, {}, planned)
    assert done is not None and done.status == "finished" and done.episodes_done == len(planned)
    rows = live(database, job_id)
    for i, key in enumerate(planned):
        mine = record(key, i, parted=True)["metrics"]
        for name in ("return", "violation_rate", "mse_safe", "mse_unsafe", "steps"):
            value, writer = rows[(key[0], key[1], key[2], name)]
            assert same(value, None if math.isnan(mine[name]) else mine[name]), (key, name)
            assert writer == (attempt if i >= DIVERGE else 1)
    with database.read() as s:
        assert done.summary["adapt"] == stored_summary(s, job_id)["adapt"]
        assert done.summary["adapt"]["return"] == pytest.approx(sum(10.0 * i + 1.0 + (0.5 if i >= DIVERGE else 0) for i in range(3, 9)) / 6)
        assert done.summary["record_mended"] is True and done.summary["superseded_rows"] == len(moved)

    # what the API serves: the job, its events, and the aggregates through its (warm) cache
    with httpx.Client(base_url=server.url, timeout=20) as http:
        body = http.get(f"/jobs/{job_id}").json()
    assert body["record_mended"] is True and body["superseded_rows"] == len(moved) and body["episodes_done"] == len(planned)
    from rich.console import Console

    from service.cli.tables import jobs_table

    console = Console(width=250, record=True)
    console.print(jobs_table([body]))
    assert f"17/17 (mended, {len(moved)} rows archived)" in console.export_text()  # what casrl status prints
    events = read_events(server.url, exp_id, 10_000, until="done")
    assert [e.data["payload"]["episode"] for e in events if e.event == DIVERGED_EVENT] == [2]
    adapt = _api_curve(server.url, exp_id, "adapt")
    assert adapt == [10.0 * i + 1.0 + (0.5 if i >= DIVERGE else 0.0) for i in range(3, 9)]
    assert _api_curve(server.url, exp_id, "eval")[:3] == [91.5, 101.5, 111.5]
    with database.read() as s:
        fresh = curves(s, MetricCache(enabled=False), exp_id, metric="return", phase="adapt")
    assert fresh["methods"][0]["mean"] == adapt


def test_a_stale_attempt_can_neither_write_nor_archive(database: Database, settings: Settings) -> None:
    exp_id, job_id, planned = make_job(database, settings)
    with database.write() as s:
        t.claim(s, job_id, 1, "host-a")
    old = sink(database, exp_id, job_id, 1)
    for i in range(STOP):
        old.write([record(planned[i], i, parted=False)])
    with database.write() as s:  # declared lost: attempt 2 takes over on host B
        assert t.requeue(s, job_id, 1, reason="lost", lost=True).attempt == 2
        t.claim(s, job_id, 2, "host-b")
    run1 = live(database, job_id)
    with pytest.raises(Superseded):  # attempt 1, still alive, writes a parted replay: refused whole
        old.write([record(planned[DIVERGE], DIVERGE, parted=True)])
    assert live(database, job_id) == run1 and archive(database, job_id) == [] and diverged_events(database, exp_id) == []

    new = sink(database, exp_id, job_id, 2)
    for i in range(DIVERGE + 1):
        new.write([record(planned[i], i, parted=True)])
    mended = live(database, job_id)
    moved = archive(database, job_id)
    assert len(moved) == (STOP - DIVERGE) * 7 and len(diverged_events(database, exp_id)) == 1
    with pytest.raises(Superseded):  # attempt 1 again, now with its own old values: still nothing
        old.write([record(planned[i], i, parted=False) for i in range(DIVERGE, STOP)])
    assert live(database, job_id) == mended and archive(database, job_id) == moved
    assert len(diverged_events(database, exp_id)) == 1
    with database.read() as s:
        assert s.get(Job, job_id).superseded_rows == len(moved)


def test_unfenced_writes_keep_first_write_wins(database: Database, settings: Settings) -> None:
    """A tool's or a test's write (no attempt) is no execution of the job: there is no trajectory to continue."""
    from service.core.records import write_records

    exp_id, job_id, planned = make_job(database, settings)
    with database.write() as s:
        write_records(s, exp_id, job_id, [record(planned[DIVERGE], DIVERGE, parted=False)])
        write_records(s, exp_id, job_id, [record(planned[DIVERGE], DIVERGE, parted=True)])
    assert live(database, job_id)[("adapt", 2, "", "return")] == (51.0, None)
    assert archive(database, job_id) == [] and diverged_events(database, exp_id) == []


def test_a_second_parted_retry_mends_again_and_keeps_both_archives(database: Database, settings: Settings) -> None:
    """Host A, then B (parts at 5), then A again (parts from B's record at 5): the record is A's last run, nothing lost."""
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    a2 = retry(database, job_id)
    for i in range(8):
        sink(database, exp_id, job_id, a2).write([record(planned[i], i, parted=True)])
    with database.write() as s:
        t.cancel_job(s, job_id)
        t.stop_cancelled(s, job_id, a2)
    a3 = retry(database, job_id, worker="host-a-again")
    for i, key in enumerate(planned):
        sink(database, exp_id, job_id, a3).write([record(key, i, parted=False)])
    rows = live(database, job_id)
    assert all(w == (a3 if schedule_position(p, e) >= (1, 2) else 1) for (p, e, _c, _n), (_v, w) in rows.items())
    moved = archive(database, job_id)
    assert {(r[5], r[6]) for r in moved} == {(1, a2), (a2, a3)} and len({r[7] for r in moved}) == 2
    assert sum(r[5] == 1 for r in moved) == (STOP - DIVERGE) * 7 and sum(r[5] == a2 for r in moved) == (8 - DIVERGE) * 7
    assert [e.payload["attempt"] for e in diverged_events(database, exp_id)] == [a2, a3]
    with database.read() as s:
        assert s.get(Job, job_id).superseded_rows == len(moved)


# ----------------------------------------------------------------------------- the cache's view
def test_a_column_loaded_after_the_mend_but_before_its_event_ends_as_the_table(database: Database, settings: Settings) -> None:
    """The race the cache must survive: a frame's seq read before the mend, its rows read after it.

    Also a frame warm before the mend, brought up to date from the events.
    """
    key = ("adapt", "return")
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    with database.read() as s:
        stale_seq = queries.event_seq(s, exp_id)
        warm = ExperimentFrame(exp_id)
        warm.refresh(s, [key])
    attempt = retry(database, job_id)
    for i in range(DIVERGE + 2):
        sink(database, exp_id, job_id, attempt).write([record(planned[i], i, parted=True)])
    late = ExperimentFrame(exp_id)
    with database.read() as s:
        late.seq = stale_seq  # the seq it read before the mend committed ...
        late._load(s, key)  # ... and the rows it read after
        late.refresh(s, [key])
        warm.refresh(s, [key])
        table = {(e, v) for _j, e, _c, v in queries.metric_values(s, exp_id, *key)}
    assert (2, 51.5) in table and (3, 61.5) in table and not any(e == 4 for e, _v in table)
    for frame in (late, warm):
        view = frame.columns[key].snapshot()
        assert sorted(zip(view.episode.tolist(), view.value.tolist())) == sorted(table)


# ----------------------------------------------------------------------------- export and import
def test_the_archive_is_exported_and_imported_and_an_unmended_export_is_unchanged(
    database: Database, settings: Settings, tmp_path: Path
) -> None:
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    plain = export_experiment(database, exp_id, tmp_path / "before")
    assert plain["version"] == 1 and not any(n.startswith("superseded") for n in plain["files"])
    assert "superseded_metric_rows" not in plain["counts"]

    attempt = retry(database, job_id)
    for i, key in enumerate(planned):
        sink(database, exp_id, job_id, attempt).write([record(key, i, parted=True)])
    with database.write() as s:
        t.finish(s, job_id, attempt, {}, planned)
    out = tmp_path / "after"
    manifest = export_experiment(database, exp_id, out)
    assert manifest["version"] == 2
    assert manifest["counts"]["superseded_metric_rows"] == (STOP - DIVERGE) * 7
    assert manifest["counts"]["superseded_episode_rows"] == STOP - DIVERGE
    header = (out / "superseded_metrics.csv").read_text().splitlines()[0]
    assert header == "job_id,mend_id,superseded_at,superseded_by,attempt,phase,episode,cell,name,value"
    jobs = json.loads((out / "jobs.json").read_text())
    assert jobs[0]["summary"]["record_mended"] is True

    target = Database.from_url(f"sqlite:///{tmp_path / 'target.db'}")
    migrate(target.engine)
    result = import_export(target, out)
    assert result.superseded_rows_added == (STOP - DIVERGE) * 8
    assert live(target, job_id).keys() == live(database, job_id).keys()
    assert all(same(live(target, job_id)[k][0], v) for k, (v, _w) in live(database, job_id).items())
    assert sorted(archive(target, job_id)) == sorted(archive(database, job_id))  # values, attempts, mend
    with target.read() as s:
        assert s.get(Job, job_id).superseded_rows == (STOP - DIVERGE) * 7
    assert import_export(target, out).superseded_rows_added == 0  # a second import changes nothing
    with target.read() as s:
        assert int(s.scalar(select(func.count()).select_from(SupersededMetric))) == (STOP - DIVERGE) * 7
    # an export from before the mend (no archive file) still imports, as every older export does
    older = Database.from_url(f"sqlite:///{tmp_path / 'older.db'}")
    migrate(older.engine)
    assert import_export(older, tmp_path / "before").superseded_rows_added == 0


def test_a_later_export_of_a_mended_job_mends_the_store_that_imported_the_earlier_one(
    database: Database, settings: Settings, tmp_path: Path
) -> None:
    """The study's path: an export while the job stood cancelled, imported elsewhere; the retry parted; export again."""
    exp_id, job_id, planned = make_job(database, settings)
    first_attempt_stops(database, exp_id, job_id, planned)
    export_experiment(database, exp_id, tmp_path / "e1")
    target = Database.from_url(f"sqlite:///{tmp_path / 'target.db'}")
    migrate(target.engine)
    import_export(target, tmp_path / "e1")
    cache = MetricCache()  # a running API's cache on the target, warm with run 1's values
    with target.read() as s:
        assert curves(s, cache, exp_id, metric="return", phase="adapt")["methods"][0]["mean"][2] == 51.0

    attempt = retry(database, job_id)
    for i, key in enumerate(planned):
        sink(database, exp_id, job_id, attempt).write([record(key, i, parted=True)])
    with database.write() as s:
        t.finish(s, job_id, attempt, {}, planned)
    export_experiment(database, exp_id, tmp_path / "e1")  # the same folder, as a committed export is refreshed
    result = import_export(target, tmp_path / "e1")
    assert result.records_mended == [job_id] and result.jobs_updated == 1

    source_rows, target_rows = live(database, job_id), live(target, job_id)
    assert target_rows.keys() == source_rows.keys()
    assert all(same(target_rows[k][0], v) for k, (v, _w) in source_rows.items())
    # the archive holds run 1's rows once: this store's copies of them were the export's archived rows
    strip = lambda rows: sorted(r[:6] for r in rows)  # noqa: E731 - key, value, writer
    assert strip(archive(target, job_id)) == strip(archive(database, job_id))
    with target.read() as s:
        job = s.get(Job, job_id)
        assert (job.status, job.episodes_done, job.superseded_rows) == ("finished", len(planned), (STOP - DIVERGE) * 7)
        assert job.summary["record_mended"] is True
        (event,) = [e for e in events_after(s, exp_id, 0, limit=10_000) if e.kind == DIVERGED_EVENT]
        assert event.payload["reason"] == "imported" and (event.payload["phase"], event.payload["episode"]) == ("adapt", 2)
        warm = curves(s, cache, exp_id, metric="return", phase="adapt")["methods"][0]["mean"]
        assert warm == curves(s, MetricCache(), exp_id, metric="return", phase="adapt")["methods"][0]["mean"]
        assert warm[2] == 51.5
        seq = queries.event_seq(s, exp_id)
    again = import_export(target, tmp_path / "e1")  # and a second import changes nothing
    assert (again.records_mended, again.superseded_rows_added, again.metric_rows_added) == ([], 0, 0)
    with target.read() as s:
        assert queries.event_seq(s, exp_id) == seq
