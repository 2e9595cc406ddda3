"""Server-sent events through a real uvicorn server and httpx streaming (SQLite and PostgreSQL)."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import uvicorn

from service.api.app import create_app
from service.cli.client import ApiClient
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.cli.sse_client import Event, follow, parse_sse
from service.core import jobs as t
from service.core.db import Database
from service.core.records import write_records
from svc_helpers import wait_until, free_port

pytestmark = pytest.mark.timeout(90)




class Server:
    """uvicorn in a thread; ``restart`` drops every open connection, as a redeploy would."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._start()

    def _start(self) -> None:
        config = uvicorn.Config(create_app(self.settings), host="127.0.0.1", port=self.port, log_level="warning",
                                timeout_graceful_shutdown=1)
        self.srv = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.srv.run, daemon=True)
        self.thread.start()
        wait_until(lambda: self.srv.started, timeout=20, what="uvicorn")

    def stop(self) -> None:
        self.srv.should_exit = True
        self.thread.join(timeout=15)

    def restart(self) -> None:
        self.stop()
        self._start()


@pytest.fixture
def server(settings: Settings) -> Iterator[Server]:
    srv = Server(settings)
    yield srv
    srv.stop()


def make_experiment(settings: Settings, seeds: int = 2) -> tuple[Database, str, list[str]]:
    database = Database.from_url(settings.resolved_database_url)
    spec = ExperimentSpec.model_validate({"name": "sse", "env": "cartpole", "methods": ["pets"], "seeds": seeds,
                                          "episodes": 3, "overrides": {"env.episode_steps": 10}})
    with database.write() as s:
        created = create_experiment(s, spec, settings)
    return database, created.experiment.id, [d.job_id for d in created.deliveries]


def record(episode: int) -> dict[str, Any]:
    return {"phase": "adapt", "episode": episode, "cell": None, "params": {}, "metrics": {"return": float(episode)}}


def run_job(database: Database, exp_id: str, job_id: str, episodes: int = 3, pause: float = 0.0) -> None:
    """claim, one metrics batch per episode, finish: 2 + episodes events."""
    with database.write() as s:
        t.claim(s, job_id, 1, "test-worker")
    for e in range(episodes):
        time.sleep(pause)
        with database.write() as s:
            write_records(s, exp_id, job_id, [record(e)])
    with database.write() as s:
        t.finish(s, job_id, 1, {})


def read_events(url: str, exp_id: str, n: int, headers: dict[str, str] | None = None, **params: Any) -> list[Event]:
    out: list[Event] = []
    with httpx.Client(base_url=url, timeout=httpx.Timeout(10.0, read=20.0)) as http:
        with http.stream("GET", f"/experiments/{exp_id}/events", params=params, headers=headers or {}) as r:
            assert r.status_code == 200 and r.headers["content-type"].startswith("text/event-stream")
            for ev in parse_sse(r.iter_lines()):
                out.append(ev)
                if len(out) >= n or ev.event == "done":
                    break
    return out


def test_events_arrive_in_order_and_resume_from_an_id(server: Server) -> None:
    database, exp_id, jobs = make_experiment(server.settings)
    run_job(database, exp_id, jobs[0])
    with database.write() as s:
        t.claim(s, jobs[1], 1, "w")  # 1 created + 5 for job 0 + 1 = 7 events
    events = read_events(server.url, exp_id, 7)
    assert [int(e.id) for e in events] == list(range(1, 8))
    assert [e.event for e in events] == ["experiment.created", "job.status", "metrics", "metrics", "metrics", "job.status", "job.status"]
    assert all(e.data["seq"] == int(e.id) for e in events)
    assert [e.data["payload"]["records"][0]["episode"] for e in events if e.event == "metrics"] == [0, 1, 2]
    assert events[5].data["payload"]["status"] == "finished" and events[5].data["job_id"] == jobs[0]

    resumed = read_events(server.url, exp_id, 3, headers={"Last-Event-ID": "4"})
    assert [int(e.id) for e in resumed] == [5, 6, 7]
    assert [int(e.id) for e in read_events(server.url, exp_id, 2, after=5)] == [6, 7]
    # a reconnecting browser sends Last-Event-ID on the same URL: the header wins over ?after=
    assert [int(e.id) for e in read_events(server.url, exp_id, 1, headers={"Last-Event-ID": "6"}, after=1)] == [7]
    with httpx.Client(base_url=server.url) as http:
        assert http.get(f"/experiments/{exp_id}/events", headers={"Last-Event-ID": "x"}).status_code == 400


def test_live_events_then_done(server: Server) -> None:
    database, exp_id, jobs = make_experiment(server.settings)
    writer = threading.Thread(target=lambda: [run_job(database, exp_id, j, pause=0.15) for j in jobs], daemon=True)
    writer.start()
    events = read_events(server.url, exp_id, 10_000, after=1, until="done")
    writer.join(timeout=30)
    assert events[-1].event == "done" and events[-1].data["status"] == "finished"
    ids = [int(e.id) for e in events[:-1]]
    assert ids == list(range(2, 2 + 2 * 5))  # every event of both jobs, in order, none twice
    assert events[-1].data["seq"] == ids[-1]


def test_follow_survives_a_server_restart(server: Server) -> None:
    database, exp_id, jobs = make_experiment(server.settings, seeds=1)
    seen: list[Event] = []
    resumed_from: list[str | None] = []
    http = httpx.Client(base_url=server.url, event_hooks={"request": [lambda req: resumed_from.append(req.headers.get("Last-Event-ID"))]})

    def consume() -> None:
        for ev in follow(http, exp_id, after=0, until_done=True, timeout=60):
            seen.append(ev)

    reader = threading.Thread(target=consume, daemon=True)
    reader.start()
    with database.write() as s:
        t.claim(s, jobs[0], 1, "w")
    wait_until(lambda: len(seen) >= 2, timeout=20, what="the first events")
    server.restart()  # drops the stream; follow reconnects with Last-Event-ID: 2
    for e in range(3):
        with database.write() as s:
            write_records(s, exp_id, jobs[0], [record(e)])
    with database.write() as s:
        t.finish(s, jobs[0], 1, {})
    reader.join(timeout=45)
    assert not reader.is_alive()
    assert [int(e.id) for e in seen if e.id] == list(range(1, 7)) and seen[-1].event == "done"
    assert resumed_from[0] == "0" and "2" in resumed_from[1:]  # the second connection resumed after event 2
    http.close()


def test_cli_wait_follows_the_stream(server: Server) -> None:
    from service.cli.progress import wait_for

    database, exp_id, jobs = make_experiment(server.settings)
    client = ApiClient(server.url)
    requested: list[str] = []
    client.http.event_hooks["request"].append(lambda req: requested.append(str(req.url)))
    writer = threading.Thread(target=lambda: [run_job(database, exp_id, j, pause=0.1) for j in jobs], daemon=True)
    writer.start()
    final = wait_for(client, exp_id, timeout=60)
    writer.join(timeout=30)
    assert final["progress"]["status"] == "finished" and final["progress"]["counts"]["finished"] == 2
    assert any(f"/experiments/{exp_id}/events" in u and "until=done" in u for u in requested)
