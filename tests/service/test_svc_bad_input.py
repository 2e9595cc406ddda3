"""Bad input that used to get past validation: each is now a 422 naming its field, and cancel is prompt.

Found by crafted requests against a real server: unknown grid axes and ``env.kwargs``
were accepted and failed later (a 500 at submission, or the job at its start), a NUL
character reached PostgreSQL (which cannot store it) as a 500, and a cancel at
``cem.population: 1000000`` took over a minute because the planner never looked at the
stop flag inside a control step.  The HTTP cases go through the real app on SQLite and
PostgreSQL; the cancel case through a real worker process.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from pydantic import ValidationError
from sqlalchemy import func, select

from casrl import RunSpec, resolve_config
from casrl.config import ConfigKeyError
from service.api.app import create_app
from service.core import jobs as t
from service.core import queries
from service.core.db import Database
from service.core.models import Episode, Experiment, Job
from service.core.queue import JobQueue
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from svc_helpers import TINY, make_settings, start_worker, stop_process, wait_until

KEY = "bad-input-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
SPEC = {"name": "bad", "env": "cartpole", "methods": ["casrl"], "seeds": 1, "episodes": 2}


@pytest.fixture
def client(tmp_path: Path, db_url: str, redis_url: str) -> Iterator[tuple[TestClient, str]]:
    settings = make_settings(tmp_path, db_url, redis_url, api_keys=[KEY])
    with TestClient(create_app(settings)) as c:
        yield c, settings.resolved_database_url


def _locs(body: dict) -> list[str]:
    return [".".join(str(p) for p in err["loc"][1:]) for err in body["detail"]]


def _nothing_stored(database_url: str) -> None:
    with Database.from_url(database_url).read() as s:
        assert s.scalar(select(func.count()).select_from(Experiment)) == 0
        assert s.scalar(select(func.count()).select_from(Job)) == 0


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"grid": {"axes": ["nope"]}}, "grid.axes"),
        ({"grid": {"size": {"nope": 2}}}, "grid.size"),
        ({"grid": {"axes": ["l"], "size": {"p_m": 2}}}, "grid.axes"),  # axes and size keys disagree
        ({"overrides": {"eval.grid_axes": ["nope"]}}, "overrides.eval.grid_axes"),
        ({"overrides": {"env.kwargs": {"bogus_kw": 1}}}, "overrides.env.kwargs"),
        ({"overrides": {"env": {"kwargs": {"bogus_kw": 1}}}}, "overrides.env.kwargs"),  # the nested spelling
        ({"methods": [{"name": "pets", "overrides": {"env.kwargs": {"bogus_kw": 1}}}]}, "methods.0.overrides.env.kwargs"),
        ({"overrides": {"env.kwargs": {"episode_steps": 5}}}, "overrides.env.kwargs"),  # env.episode_steps sets it
        ({"name": "a\u0000b"}, "name"),
        ({"overrides": {"env.kwargs": {"render_mode": "a\u0000b"}}}, "overrides"),
        ({"overrides": {"env.kwargs": {"a\u0000": 1}}}, "overrides"),  # a NUL in a mapping key
        ({"methods": [{"name": "casrl", "overrides": {"env.kwargs": {"render_mode": "a\u0000b"}}}]}, "methods.0.overrides"),
        ({"grid": {"lockstep": True}}, "grid"),  # the smoke planner samples per-row noise: no lockstep
    ],
)
def test_bad_input_is_a_422_naming_the_field(client: tuple[TestClient, str], change: dict, field: str) -> None:
    http, database_url = client
    r = http.post("/experiments", json={**SPEC, **change}, headers=AUTH)
    assert r.status_code == 422, r.text[:500]
    assert field in _locs(r.json()), r.json()
    assert r.json()["message"].startswith(f"{field}:"), r.json()["message"]
    _nothing_stored(database_url)


def test_a_nul_is_named_where_it_is(client: tuple[TestClient, str]) -> None:
    http, _ = client
    r = http.post("/experiments", json={**SPEC, "overrides": {"env.kwargs": {"render_mode": "a\u0000b"}}}, headers=AUTH)
    assert "env.kwargs.render_mode" in r.json()["message"] and "NUL" in r.json()["message"]


def test_a_planner_too_large_to_cancel_promptly_is_refused(client: tuple[TestClient, str]) -> None:
    """Once: ``cem.population: 1000000`` fitted in memory, was accepted, and a cancel took 67 s."""
    http, database_url = client
    r = http.post("/experiments", json={**SPEC, "overrides": {"cem.population": 1_000_000}}, headers=AUTH)
    assert r.status_code == 422, r.text[:500]
    assert r.json()["message"].startswith("overrides: cem.population=1000000"), r.json()["message"]
    assert "CASRL_PLANNER_STEP_WORK" in r.json()["message"]
    _nothing_stored(database_url)


def test_good_input_next_to_the_bad_is_still_accepted(client: tuple[TestClient, str]) -> None:
    """The checks refuse only what cannot run: a real constructor argument, real axes, plain text."""
    http, _ = client
    ok = {
        **SPEC, "name": "ünïcode ok", "overrides": {"env.kwargs": {"force_mag": 8.0}},
        "grid": {"axes": ["l", "p_m"], "size": 2},
    }
    r = http.post("/experiments", json=ok, headers=AUTH)
    assert r.status_code == 201, r.text[:500]
    # lockstep evaluation where the rollouts allow it (the study planner), and the job's config says so
    r = http.post("/experiments", json={**SPEC, "preset": "study", "grid": {"size": 2, "lockstep": True}}, headers=AUTH)
    assert r.status_code == 201, r.text[:500]
    jobs = http.get(f"/experiments/{r.json()['id']}/jobs").json()["items"]
    assert jobs and all(j["run_spec"]["overrides"]["eval.lockstep"] is True for j in jobs), jobs[:1]


def test_a_lone_surrogate_in_the_name_is_refused() -> None:
    with pytest.raises(ValidationError) as err:
        ExperimentSpec.model_validate({**SPEC, "name": "a\ud800b"})
    assert [e["loc"] for e in err.value.errors()] == [("name",)]
    with pytest.raises(ValidationError) as err:
        ExperimentSpec.model_validate({**SPEC, "overrides": {"env.kwargs": {"render_mode": "\udfff"}}})
    assert [e["loc"] for e in err.value.errors()] == [("overrides",)]


# ---------------------------------------------------------------------- the library itself
def test_resolve_config_refuses_unknown_env_kwargs() -> None:
    """The library refuses them when the run is configured (its CLI too), not when the env is built."""
    with pytest.raises(ConfigKeyError) as err:
        resolve_config(RunSpec(env="cartpole", overrides={"env.kwargs": {"bogus_kw": 1}}))
    assert err.value.key == "env.kwargs" and "bogus_kw" in str(err.value) and "force_mag" in str(err.value)
    with pytest.raises(ConfigKeyError) as err:
        resolve_config(RunSpec(env="feeding", overrides={"env.kwargs": {"force_mag": 1.0}}))  # cart-pole's, not feeding's
    assert err.value.key == "env.kwargs"
    with pytest.raises(ConfigKeyError) as err:
        resolve_config(RunSpec(env="cartpole", overrides={"eval.grid_axes": ["nope"]}))
    assert err.value.key == "eval.grid_axes"


def test_resolve_config_accepts_the_constructors_own_arguments() -> None:
    from casrl.registry import make_env

    cfg = resolve_config(RunSpec(env="cartpole", overrides={"env.kwargs": {"force_mag": 8.0, "substeps": 5}}))
    env = make_env("cartpole", cfg.env.episode_steps, **cfg.env.kwargs)  # what run() does with them
    env.close()


# ---------------------------------------------------------------------- cancel at the largest size
#: the largest smoke cart-pole population the service accepts (service.core.bounds: one horizon step
#: within its work budget), with enough iterations that one control step takes far longer than the bound
LARGE = {"cem.population": 17_000, "cem.iterations": 50}
#: cancel request to the job's row saying cancelled: the heartbeat's poll, a few horizon steps, the write
CANCEL_BOUND_S = 5.0


@pytest.mark.timeout(180)
def test_cancel_lands_within_seconds_at_the_largest_accepted_population(
    tmp_path: Path, sqlite_url: str, redis_url: str
) -> None:
    settings: Settings = make_settings(tmp_path, sqlite_url, redis_url)
    spec = ExperimentSpec.model_validate(
        {"name": "big", "env": "cartpole", "methods": ["casrl"], "seeds": 1, "episodes": 2,
         "overrides": {**TINY, **LARGE}, "resources": {"threads": 1}}
    )
    spec.check_configs()  # accepted: the size is within the service's bounds
    db = Database.from_url(settings.resolved_database_url)
    with db.write() as s:
        created = create_experiment(s, spec, settings)
    JobQueue.from_settings(settings).enqueue(created.deliveries)
    [job_id] = [d.job_id for d in created.deliveries]

    def job() -> Job:
        with db.read() as s:
            return queries.get_job(s, job_id)

    worker = start_worker(settings, "--burst")
    try:
        # the random pre-training episode is stored; then h is fitted and the first planned step starts
        wait_until(lambda: job().episodes_done >= 1, timeout=120, what="the pre-training episode")
        time.sleep(3.0)  # well inside the first planned control step (tens of seconds without the fix)
        assert job().status == "running"
        with db.write() as s:
            t.cancel_job(s, job_id)
        asked = time.monotonic()
        j = wait_until(lambda: (x := job()).status != "running" and x, timeout=30, interval=0.05, what="the cancel")
        latency = time.monotonic() - asked
        assert worker.wait(timeout=60) == 0
    finally:
        log = stop_process(worker)
    assert j.status == "cancelled", (j.status, j.error, log[-2000:])
    assert latency < CANCEL_BOUND_S, f"cancelled {latency:.1f} s after the request"
    with db.read() as s:
        kept = s.scalar(select(func.count()).select_from(Episode).where(Episode.job_id == job_id))
    assert kept == 1  # the pre-training episode, nothing of the abandoned one
