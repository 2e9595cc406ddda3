"""The HTTP API through FastAPI's TestClient (pure API behaviour; real Redis and DB)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from rq import Queue
from rq.serializers import JSONSerializer

from service.api.app import create_app
from service.core.queue import connect
from service.core.settings import Settings
from service.core import jobs as t
from service.core.records import write_records
from svc_helpers import make_settings, rq_queue

KEY = "s3cret-key"
AUTH = {"Authorization": f"Bearer {KEY}"}
SPEC = {"name": "api", "env": "cartpole", "methods": ["casrl"], "seeds": 3, "episodes": 2}


@pytest.fixture
def api_settings(tmp_path: Path, db_url: str, redis_url: str) -> Settings:
    return make_settings(tmp_path, db_url, redis_url, api_keys=[KEY])


@pytest.fixture
def client(api_settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(api_settings)) as c:
        yield c


def test_submit_stores_and_enqueues(client: TestClient, api_settings: Settings) -> None:
    r = client.post("/experiments", json=SPEC, headers=AUTH)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["job_count"] == 3 and body["created"] is True
    assert [(j["method"], j["seed"], j["status"]) for j in body["jobs"]] == [("casrl", s, "queued") for s in range(3)]
    assert body["jobs"][0]["key"] == f"{body['id']}/cartpole/casrl/0"
    q = rq_queue(api_settings)
    assert sorted(q.job_ids) == sorted(f"{j['id']}-a1" for j in body["jobs"])
    rq_job = q.fetch_job(body["jobs"][0]["id"] + "-a1")
    assert rq_job.timeout == api_settings.job_timeout_s and rq_job.args == [body["jobs"][0]["id"], 1]


def test_the_job_row_carries_the_run_contract(client: TestClient, api_settings: Settings) -> None:
    """``run_spec`` is ``casrl.RunSpec.model_dump()`` and ``config`` the resolved ``casrl.Config``."""
    from casrl import RunSpec, resolve_config
    from service.core.db import Database
    from service.core.models import Job

    r = client.post("/experiments", json={**SPEC, "seeds": 1, "overrides": {"cem.population": 30}}, headers=AUTH)
    job_id = r.json()["jobs"][0]["id"]
    db = Database.from_url(api_settings.resolved_database_url)
    with db.read() as s:
        job = s.get(Job, job_id)
        run = RunSpec.model_validate(job.run_spec)
        assert job.run_spec == run.model_dump(mode="json")
        assert job.config == resolve_config(run).model_dump(mode="json") and job.config["cem"]["population"] == 30


def test_idempotency_key_returns_the_same_experiment(client: TestClient, api_settings: Settings) -> None:
    h = {**AUTH, "Idempotency-Key": "abc-123"}
    first = client.post("/experiments", json=SPEC, headers=h)
    second = client.post("/experiments", json=SPEC, headers=h)
    assert first.status_code == 201 and second.status_code == 200
    assert second.json()["id"] == first.json()["id"] and second.json()["created"] is False
    assert [j["id"] for j in second.json()["jobs"]] == [j["id"] for j in first.json()["jobs"]]
    assert client.get("/experiments").json()["total"] == 1
    q = rq_queue(api_settings)
    assert q.count == 3  # nothing enqueued twice
    conflict = client.post("/experiments", json={**SPEC, "seeds": 4}, headers=h)
    assert conflict.status_code == 409


def test_writes_need_a_key_reads_do_not(client: TestClient) -> None:
    assert client.post("/experiments", json=SPEC).status_code == 401
    assert client.post("/experiments", json=SPEC, headers={"Authorization": "Bearer wrong"}).status_code == 401
    assert client.post("/experiments", json=SPEC, headers={"X-API-Key": "wrong"}).status_code == 401
    r = client.post("/experiments", json=SPEC, headers={"X-API-Key": KEY})
    assert r.status_code == 201
    exp_id, job_id = r.json()["id"], r.json()["jobs"][0]["id"]
    for path in (f"/experiments/{exp_id}/cancel", f"/experiments/{exp_id}/cancel?keep_running=true", f"/jobs/{job_id}/cancel",
                 f"/jobs/{job_id}/retry", f"/jobs/{job_id}/promote"):
        assert client.post(path).status_code == 401, path
    assert client.get(f"/experiments/{exp_id}").status_code == 200
    assert client.get(f"/jobs/{job_id}").status_code == 200


@pytest.mark.parametrize(
    ("change", "field"),
    [({"seeds": 0}, "seeds"), ({"env": "atari"}, "env"), ({"methods": ["zzz"]}, "methods.0.name"),
     ({"overrides": {"cem.nope": 1}}, "overrides"), ({"extra": 1}, "extra")],
)
def test_bad_spec_is_422_naming_the_field(client: TestClient, change: dict, field: str) -> None:
    r = client.post("/experiments", json={**SPEC, **change}, headers=AUTH)
    assert r.status_code == 422
    assert r.json()["message"].startswith(field), r.json()["message"]
    assert any(".".join(map(str, d["loc"][1:])).startswith(field) for d in r.json()["detail"])


@pytest.mark.parametrize(
    ("overrides", "names"),
    [({"cem.elites": 5000}, "cem.elites"), ({"ensemble.members": 3}, "ensemble.members"),
     ({"anp.heads": 3}, "anp.heads"), ({"planner.particles": 7}, "planner.particles")],
)
def test_cross_field_rules_are_a_422_at_submission(client: TestClient, overrides: dict, names: str) -> None:
    """Once accepted with 201 and failed in the worker: the library's cross-field rules run at submission."""
    r = client.post("/experiments", json={**SPEC, "overrides": overrides}, headers=AUTH)
    assert r.status_code == 422, r.text
    message = r.json()["message"]
    assert message.startswith("overrides") and names in message, message
    assert client.get("/experiments").json()["total"] == 0


def test_reads_progress_metrics_and_pagination(client: TestClient, api_settings: Settings) -> None:
    ids = [client.post("/experiments", json={**SPEC, "name": f"e{i}"}, headers=AUTH).json() for i in range(3)]
    page = client.get("/experiments", params={"limit": 2}).json()
    assert page["total"] == 3 and [e["name"] for e in page["items"]] == ["e2", "e1"]
    assert [e["name"] for e in client.get("/experiments", params={"limit": 2, "offset": 2}).json()["items"]] == ["e0"]
    exp = ids[0]
    job_id = exp["jobs"][0]["id"]
    from service.core.db import Database

    db = Database.from_url(api_settings.resolved_database_url)
    with db.write() as s:
        t.claim(s, job_id, 1, "w")
        t.heartbeat(s, job_id, 1, {"episodes_done": 1, "episodes_total": 2, "current_phase": "adapt", "current_episode": 0})
        write_records(s, exp["id"], job_id, [
            {"phase": "adapt", "episode": e, "cell": None, "params": {}, "metrics": {"return": float(e), "steps": 10.0}}
            for e in range(3)
        ] + [{"phase": "eval", "episode": 0, "cell": "0-0-0", "params": {}, "metrics": {"return": 5.0}}])
    detail = client.get(f"/experiments/{exp['id']}").json()
    assert detail["progress"]["counts"]["running"] == 1 and detail["progress"]["status"] == "running"
    assert detail["methods"][0]["method"] == "casrl" and detail["methods"][0]["progress"]["total"] == 3
    job = client.get(f"/jobs/{job_id}").json()
    assert job["status"] == "running" and job["current_episode"] == 0 and job["heartbeat_at"]
    assert job["checkpoint_uri"].endswith(f"jobs/{job_id}/checkpoints")
    first = client.get(f"/jobs/{job_id}/metrics", params={"limit": 4}).json()
    assert len(first["items"]) == 4 and first["next_cursor"] is not None
    rest = client.get(f"/jobs/{job_id}/metrics", params={"limit": 4, "cursor": first["next_cursor"]}).json()
    assert len(rest["items"]) == 3 and rest["next_cursor"] is None
    evals = client.get(f"/jobs/{job_id}/metrics", params={"phase": "eval"}).json()["items"]
    assert evals == [{"id": evals[0]["id"], "phase": "eval", "episode": 0, "cell": "0-0-0", "name": "return", "value": 5.0}]
    assert client.get(f"/jobs/{job_id}/metrics", params={"phase": "warmup"}).status_code == 422
    listing = client.get(f"/experiments/{exp['id']}/jobs", params={"status": "running"}).json()
    assert listing["total"] == 1 and listing["items"][0]["id"] == job_id


def test_cancel_and_retry(client: TestClient, api_settings: Settings) -> None:
    exp = client.post("/experiments", json=SPEC, headers=AUTH).json()
    j0 = exp["jobs"][0]["id"]
    from service.core.db import Database

    with Database.from_url(api_settings.resolved_database_url).write() as s:
        t.claim(s, j0, 1, "w")
    assert client.post(f"/jobs/{j0}/retry", headers=AUTH).status_code == 409  # running
    r = client.post(f"/experiments/{exp['id']}/cancel", headers=AUTH).json()
    assert r == {"id": exp["id"], "cancelled": 2, "stopping": 1}
    assert client.get(f"/jobs/{j0}").json()["cancel_requested"] is True
    j1 = exp["jobs"][1]["id"]
    assert client.get(f"/jobs/{j1}").json()["status"] == "cancelled"
    retried = client.post(f"/jobs/{j1}/retry", headers=AUTH)
    assert retried.status_code == 200 and retried.json()["status"] == "queued" and retried.json()["attempt"] == 2
    q = rq_queue(api_settings)
    assert f"{j1}-a2" in q.job_ids


def test_a_drain_cancels_the_queued_jobs_and_lets_the_running_one_finish(
    client: TestClient, api_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``casrl cancel EXP --keep-running``: the stop of a session that should leave no job half-done."""
    from typer.testing import CliRunner

    from service.cli import app, jobs as cli_jobs
    from service.cli.client import ApiClient
    from service.core.db import Database

    exp = client.post("/experiments", json=SPEC, headers=AUTH).json()
    a, b, c = (j["id"] for j in exp["jobs"])
    with Database.from_url(api_settings.resolved_database_url).write() as s:
        t.claim(s, a, 1, "w")
    api = ApiClient("http://testserver", KEY)
    api.http = client
    client.headers.update(AUTH)
    monkeypatch.setattr(cli_jobs, "api_client", lambda url, key: api)
    result = CliRunner().invoke(app, ["cancel", exp["id"], "--keep-running"])
    assert result.exit_code == 0, result.output
    assert "2 queued jobs cancelled, 0 running jobs stopping" in result.output
    running = client.get(f"/jobs/{a}").json()
    assert running["status"] == "running" and running["cancel_requested"] is False  # it finishes
    assert {client.get(f"/jobs/{j}").json()["status"] for j in (b, c)} == {"cancelled"}
    again = client.post("/experiments", json=SPEC, headers=AUTH).json()  # the next session resubmits
    assert again["id"] == exp["id"] and again["reuse"]["resumed"] == 2 and again["reuse"]["in_flight"] == 1


def test_promote_runs_a_queued_job_next(client: TestClient, api_settings: Settings) -> None:
    exp = client.post("/experiments", json=SPEC, headers=AUTH).json()
    a, b, c = (j["id"] for j in exp["jobs"])
    q = rq_queue(api_settings)
    assert q.job_ids == [f"{a}-a1", f"{b}-a1", f"{c}-a1"]
    r = client.post(f"/jobs/{c}/promote", headers=AUTH)
    assert r.status_code == 200 and r.json() == {"id": c, "queue": "cpu"}
    assert q.job_ids == [f"{c}-a1", f"{a}-a1", f"{b}-a1"]  # moved, not copied
    from service.core.db import Database

    with Database.from_url(api_settings.resolved_database_url).write() as s:
        t.claim(s, c, 1, "w")
    running = client.post(f"/jobs/{c}/promote", headers=AUTH)
    assert running.status_code == 409 and "running" in running.json()["detail"]
    q.remove(f"{b}-a1")  # queued in the store, gone from Redis (the reaper's case)
    gone = client.post(f"/jobs/{b}/promote", headers=AUTH)
    assert gone.status_code == 409 and "reaper" in gone.json()["detail"]
    assert client.post("/jobs/job_0123456789abcdef01234567/promote", headers=AUTH).status_code == 404
    high = client.post("/experiments", json={**SPEC, "name": "urgent", "priority": "high"}, headers=AUTH).json()
    h0, h1, h2 = (j["id"] for j in high["jobs"])
    moved = client.post(f"/jobs/{h2}/promote", headers=AUTH).json()
    assert moved == {"id": h2, "queue": "cpu-high"}  # within its own queue: priorities still hold
    assert rq_queue(api_settings, "cpu-high").job_ids == [f"{h2}-a1", f"{h0}-a1", f"{h1}-a1"]
    assert q.job_ids == [f"{c}-a1", f"{a}-a1"]  # the normal queue is untouched (b's entry was removed above)


def test_casrl_promote_selects_within_an_experiment(
    client: TestClient, api_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``casrl promote -e EXP -s 2 -s 1``: the selection goes to the head in seed-major order."""
    from typer.testing import CliRunner

    from service.cli import app, jobs as cli_jobs
    from service.cli.client import ApiClient

    # not in alphabetical order: the selection must follow the experiment's queue, not the API's listing
    exp = client.post("/experiments", json={**SPEC, "methods": ["pets", "maml", "casrl"], "seeds": 3}, headers=AUTH).json()
    api = ApiClient("http://testserver", KEY)
    api.http = client  # the TestClient is an httpx.Client: the CLI's own client over the app
    client.headers.update(AUTH)
    monkeypatch.setattr(cli_jobs, "api_client", lambda url, key: api)
    result = CliRunner().invoke(app, ["promote", "-e", exp["id"], "-s", "2", "-s", "1", "-m", "maml", "-m", "pets"])
    assert result.exit_code == 0, result.output
    by_key = {(j["method"], j["seed"]): j["id"] for j in exp["jobs"]}
    want = [by_key[k] for k in (("pets", 1), ("maml", 1), ("pets", 2), ("maml", 2))]  # seed-major, the spec's method order
    assert rq_queue(api_settings).job_ids[:4] == [f"{j}-a1" for j in want]
    assert [line.split(":")[0] for line in result.output.splitlines() if line.startswith("job_")] == want
    nothing = CliRunner().invoke(app, ["promote", "-e", exp["id"], "-m", "sac"])
    assert nothing.exit_code == 1 and "nothing to promote" in nothing.output
    assert CliRunner().invoke(app, ["promote"]).exit_code == 2  # neither ids nor an experiment


def test_casrl_promote_interleaves_paired_experiments_seed_by_seed(
    client: TestClient, api_settings: Settings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``casrl promote -e VARIANT -e BASE``: at each seed the variant's jobs, then the base's, so pairs finish together."""
    from typer.testing import CliRunner

    from service.cli import app, jobs as cli_jobs
    from service.cli.client import ApiClient

    variant = client.post("/experiments", json={**SPEC, "name": "variant", "methods": ["casrl", "pets"], "seeds": 3},
                          headers=AUTH).json()
    base = client.post("/experiments", json={**SPEC, "name": "base", "methods": ["casrl"], "seeds": 3}, headers=AUTH).json()
    api = ApiClient("http://testserver", KEY)
    api.http = client
    client.headers.update(AUTH)
    monkeypatch.setattr(cli_jobs, "api_client", lambda url, key: api)
    result = CliRunner().invoke(app, ["promote", "-e", variant["id"], "-e", base["id"], "-s", "2", "-s", "1"])
    assert result.exit_code == 0, result.output
    v = {(j["method"], j["seed"]): j["id"] for j in variant["jobs"]}
    b = {j["seed"]: j["id"] for j in base["jobs"]}
    want = [v["casrl", 1], v["pets", 1], b[1], v["casrl", 2], v["pets", 2], b[2]]
    assert rq_queue(api_settings).job_ids[:6] == [f"{j}-a1" for j in want]
    # without a seed filter every queued job of both moves, seed 0's pair first
    CliRunner().invoke(app, ["promote", "-e", variant["id"], "-e", base["id"]])
    assert rq_queue(api_settings).job_ids[:3] == [f"{j}-a1" for j in (v["casrl", 0], v["pets", 0], b[0])]


def test_unknown_ids(client: TestClient) -> None:
    assert client.get("/experiments/exp_0000000000000000").status_code == 404
    assert client.get("/jobs/job_000000000000000000000000").status_code == 404
    assert client.get("/jobs/..%2F..%2Fetc").status_code in (404, 422)
    assert client.post("/jobs/job_000000000000000000000000/cancel", headers=AUTH).status_code == 404


def test_health(client: TestClient, api_settings: Settings) -> None:
    r = client.get("/health")
    assert r.status_code == 200
    body = r.json()
    assert body["redis"]["ok"] and body["database"]["ok"] and body["store"]["ok"] and body["auth"] is True
    assert body["workers"] == 0
    # which deployment this is: what a worker must share to serve it
    assert body["queue_namespace"] == rq_queue(api_settings).name.split(":")[0] == f"casrl-{body['store_id'][:12]}"
    assert body["artifact_root"] == api_settings.resolved_artifact_url and body["database_url"]


def test_a_queued_job_no_worker_serves_says_what_it_waits_for(client: TestClient) -> None:
    r = client.post("/experiments", json={**SPEC, "seeds": 1, "resources": {"device": "cuda"}}, headers=AUTH)
    assert r.status_code == 201 and "waiting for a cuda worker" in r.json()["warnings"][0]
    job_id = r.json()["jobs"][0]["id"]
    assert client.get(f"/jobs/{job_id}").json()["waiting_for"] == "waiting for a cuda worker"
    jobs = client.get(f"/experiments/{r.json()['id']}/jobs").json()["items"]
    assert [j["waiting_for"] for j in jobs] == ["waiting for a cuda worker"]
    progress = client.get(f"/experiments/{r.json()['id']}").json()["progress"]
    assert progress["episodes_done"] == 0 and progress["episodes_total"] > 0  # planned when submitted


def test_results_endpoints_are_documented() -> None:
    from service.core.settings import Settings

    schema = create_app(Settings()).openapi()
    for path, model in (("curves", "CurvesOut"), ("heatmap", "HeatmapOut"), ("model-error", "ModelErrorOut"),
                        ("summary", "SummaryOut"), ("claims", "ClaimsOut")):
        ok = schema["paths"][f"/experiments/{{experiment_id}}/{path}"]["get"]["responses"]["200"]
        assert ok["content"]["application/json"]["schema"]["$ref"].endswith(model), path
    assert "mean" in schema["components"]["schemas"]["CurveOut"]["properties"]


def test_methods_serve_the_figures_colours_and_their_rule(client: TestClient) -> None:
    from casrl.registry import available_envs, available_methods
    from service.results.palette import ORDER, color

    body = client.get("/methods").json()
    names = [m["name"] for m in body["methods"]]
    assert sorted(names) == sorted(available_methods()) and names[: len(ORDER)] == list(ORDER)  # the figures' order
    assert all(m["color"] == color(m["name"]) for m in body["methods"]) and body["methods"][0]["color"] == "#d62728"
    assert body["envs"] == available_envs() and body["phases"] == ["pretrain", "adapt", "eval"]
    # the rule the dashboard applies to a method this version does not know gives the figures' colour
    unknown = "some-retired-method"
    rule = body["palette"][(len(body["order"]) + sum(map(ord, unknown))) % len(body["palette"])]
    assert rule == color(unknown) and unknown not in names


def test_health_reports_a_dead_redis(tmp_path: Path, sqlite_url: str) -> None:
    settings = make_settings(tmp_path, sqlite_url, "redis://127.0.0.1:1/0")
    with TestClient(create_app(settings)) as c:
        r = c.get("/health")
        assert r.status_code == 503 and r.json()["redis"]["ok"] is False and r.json()["database"]["ok"] is True
        # the jobs are stored anyway; the reaper delivers them once Redis answers
        sub = c.post("/experiments", json=SPEC)
        assert sub.status_code == 201 and sub.json()["warnings"]
