"""Submitting the same spec again runs only what is missing (service.experiments.resubmit).

Over HTTP with real Redis and both databases: finished jobs are kept, failed ones
resumed, in-flight ones left alone, added seeds created, another experiment's finished
results adopted, and a changed configuration is new work.  With a real worker process:
a second submission enqueues nothing for finished work and resumes a cancelled job from
its checkpoint.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service.api.app import create_app
from service.core.queue import JobQueue
from service.core.contract import run_key
from service.core.settings import Settings
from service.core import jobs as t
from service.core.db import Database
from service.core.models import Job, Metric
from service.core.records import write_records
from svc_helpers import TINY, make_settings, start_worker, stop_process, wait_until

SPEC = {"name": "again", "env": "cartpole", "methods": ["casrl"], "seeds": 2, "episodes": 2, "overrides": TINY,
        "resources": {"threads": 1}}


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def queued_ids(settings: Settings) -> list[str]:
    return sorted(JobQueue.from_settings(settings).queue("cpu").job_ids)


def metric_count(db: Database, job_id: str) -> int:
    with db.read() as s:
        return int(s.scalar(select(func.count()).select_from(Metric).where(Metric.job_id == job_id)) or 0)


def test_run_key_is_the_library_checkpoint_fingerprint() -> None:
    """Same key <=> the library would resume one job's checkpoint for the other."""
    from casrl.run import resolve_config
    from casrl.spec import RunSpec

    rs = {"env": "cartpole", "method": "casrl", "seed": 3, "episodes": 2, "preset": "smoke", "overrides": TINY,
          "device": "cpu", "threads": 1}
    spec = RunSpec(**rs)
    fingerprint = json.dumps({"spec": spec.model_dump(exclude={"device", "threads"}), "config": resolve_config(spec).model_dump()}, sort_keys=True)
    assert run_key(rs) == hashlib.sha256(fingerprint.encode()).hexdigest()
    assert run_key({**rs, "device": "cuda", "threads": 8}) == run_key(rs)  # where it runs is not what it computes
    assert run_key({**rs, "seed": 4}) != run_key(rs)
    assert run_key({**rs, "overrides": {**TINY, "cem.population": 41}}) != run_key(rs)


def test_resubmission_runs_only_what_is_missing(client: TestClient, settings: Settings) -> None:
    db = Database.from_url(settings.resolved_database_url)
    first = client.post("/experiments", json=SPEC)
    assert first.status_code == 201 and first.json()["reuse"] == {"added": 2, "adopted": 0}
    exp_id = first.json()["id"]
    j0, j1 = (j["id"] for j in first.json()["jobs"])
    assert queued_ids(settings) == sorted([f"{j0}-a1", f"{j1}-a1"])
    record = {"phase": "adapt", "episode": 0, "cell": None, "params": {}, "metrics": {"return": 7.0, "violation_rate": 0.25}}
    with db.write() as s:
        t.claim(s, j0, 1, "w")
        write_records(s, exp_id, j0, [record])
        t.finish(s, j0, 1, {})
        t.claim(s, j1, 1, "w")
        t.fail(s, j1, 1, "FloatingPointError: boom", None)

    second = client.post("/experiments", json=SPEC)
    assert second.status_code == 200 and second.json()["id"] == exp_id and second.json()["created"] is False
    assert second.json()["reuse"] == {"kept": 1, "resumed": 1, "added": 0, "in_flight": 0}
    assert queued_ids(settings) == sorted([f"{j0}-a1", f"{j1}-a1", f"{j1}-a2"])  # only the failed job, once more
    with db.read() as s:
        assert (s.get(Job, j0).status, s.get(Job, j0).attempt) == ("finished", 1)
        assert (s.get(Job, j1).status, s.get(Job, j1).attempt) == ("queued", 2)

    third = client.post("/experiments", json=SPEC)  # nothing is missing now: nothing is enqueued
    assert third.json()["reuse"] == {"kept": 1, "resumed": 0, "added": 0, "in_flight": 1}
    assert len(queued_ids(settings)) == 3

    more = client.post("/experiments", json={**SPEC, "seeds": 3})  # the same study with one more seed
    assert more.status_code == 200 and more.json()["id"] == exp_id
    assert more.json()["reuse"] == {"kept": 1, "resumed": 0, "added": 1, "in_flight": 1}
    assert more.json()["job_count"] == 3 and more.json()["spec"]["seeds"] == 3
    assert len(queued_ids(settings)) == 4

    other = client.post("/experiments", json={**SPEC, "name": "elsewhere"})  # another study, same jobs
    assert other.status_code == 201 and other.json()["id"] != exp_id
    assert other.json()["reuse"] == {"added": 1, "adopted": 1}
    adopted = next(j for j in other.json()["jobs"] if j["seed"] == 0)
    assert adopted["status"] == "finished" and metric_count(db, adopted["id"]) == metric_count(db, j0) == 2
    assert len(queued_ids(settings)) == 5  # seed 1 of the new study only

    changed = client.post("/experiments", json={**SPEC, "overrides": {**TINY, "cem.population": 41}})
    assert changed.status_code == 201 and changed.json()["id"] != exp_id  # a new configuration is new work
    assert changed.json()["reuse"] == {"added": 2, "adopted": 0}


@pytest.mark.timeout(240)
def test_a_real_worker_never_reruns_finished_work_and_resumes_a_cancelled_job(
    tmp_path: Path, sqlite_url: str, redis_url: str
) -> None:
    """One database is enough here (the HTTP test above runs on both): the point is the real run."""
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    db = Database.from_url(settings.resolved_database_url)
    spec = {**SPEC, "name": "resume", "episodes": 40}
    with TestClient(create_app(settings)) as client:
        _cancel_and_resume(client, settings, db, spec)


def _cancel_and_resume(client: TestClient, settings: Settings, db: Database, spec: dict) -> None:
    first = client.post("/experiments", json=spec).json()
    j0, j1 = (j["id"] for j in first["jobs"])

    def job(job_id: str) -> Job:
        with db.read() as s:
            return s.get(Job, job_id)

    worker = start_worker(settings)
    try:
        wait_until(lambda: job(j0).status == "finished", 120, 0.2, "seed 0 to finish")
        wait_until(lambda: job(j1).status == "running" and metric_count(db, j1) > 0 and job(j1).episodes_done >= 3, 60, 0.05,
                   "seed 1 to be a few episodes in")
        assert client.post(f"/jobs/{j1}/cancel").status_code == 200
        wait_until(lambda: job(j1).status == "cancelled", 60, 0.1, "seed 1 to stop")
        done_before, rows_before, rows_j0 = job(j1).episodes_done, metric_count(db, j1), metric_count(db, j0)
        assert 0 < done_before < job(j1).episodes_total

        again = client.post("/experiments", json=spec).json()
        assert again["id"] == first["id"] and again["reuse"] == {"kept": 1, "resumed": 1, "added": 0, "in_flight": 0}
        wait_until(lambda: job(j1).status == "finished", 120, 0.2, "seed 1 to finish after resuming")
    finally:
        out = stop_process(worker)
    resumed = job(j1)
    assert resumed.attempt == 2, out[-2000:]
    assert resumed.summary["resumed_from"] >= done_before - 1 > 0  # from its checkpoint, not from scratch
    assert metric_count(db, j1) > rows_before
    finished = job(j0)
    assert (finished.attempt, metric_count(db, j0)) == (1, rows_j0)  # never re-run
    assert not any(i.startswith(j0) for i in queued_ids(settings) if not i.endswith("-a1"))


# ----------------------------------------------------------------------------- the committed study
@pytest.mark.parametrize(("spec", "export", "at_least"), [("paper-cartpole.yaml", "cartpole", 35),
                                                          ("paper-feeding.yaml", "feeding-input-clip", 4)])
def test_the_committed_study_still_resolves_to_its_run_keys(spec: str, export: str, at_least: int) -> None:
    """Submitting a study's spec again must keep the committed study's finished jobs.

    A library change that alters any of their resolved configurations (a new config field
    in the dump, a preset tweak) changes their run keys, and the next submission would
    re-run the whole study.  A new field whose default keeps the old behaviour belongs in
    its section's ``added_later``; a deliberate change must say so in docs/results.md and
    re-run the study."""
    from service.experiments.spec import load_spec_file
    from svc_helpers import ROOT

    keys = {(p.method, p.seed): run_key(p) for p in load_spec_file(ROOT / "examples" / spec).expand()}
    jobs = json.loads((ROOT / "docs/data/study" / export / "jobs.json").read_text())
    jobs = jobs["jobs"] if isinstance(jobs, dict) else jobs
    finished = [j for j in jobs if j["status"] == "finished"]
    assert len(finished) >= at_least
    changed = sorted(f"{j['method']}/{j['seed']}" for j in finished if keys.get((j["method"], j["seed"])) != j["run_key"])
    assert not changed, f"these finished study jobs would run again: {changed}"


def test_a_field_added_later_stays_out_of_the_dump_at_its_default() -> None:
    from casrl import RunSpec, resolve_config

    cartpole = resolve_config(RunSpec(env="cartpole", method="casrl")).model_dump()
    assert "input_clip" not in cartpole["anp"]  # the default (off): the config's JSON is what it was before
    clipped = resolve_config(RunSpec(env="cartpole", method="casrl", overrides={"anp.input_clip": 3.0}))
    assert clipped.model_dump()["anp"]["input_clip"] == 3.0 and clipped.anp.input_clip == 3.0
    feeding = resolve_config(RunSpec(env="feeding", method="casrl", preset="study")).model_dump()
    assert feeding["anp"]["input_clip"] == 5.0
    from casrl.config import Config

    assert Config.model_validate(cartpole).anp.input_clip is None  # a dump without it loads back to the default
    for floor in ("input_std_floor", "delta_std_floor"):  # off in every preset: nothing the studies ran changes
        assert floor not in cartpole["ensemble"] and floor not in feeding["ensemble"]
        floored = resolve_config(RunSpec(env="feeding", method="pets", preset="study", overrides={f"ensemble.{floor}": 0.05}))
        assert floored.model_dump()["ensemble"][floor] == 0.05
