"""Through real sockets: uvicorn in a thread, the CLI as a subprocess, and ``casrl up``."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import uvicorn
import yaml

from service.api.app import create_app
from service.api.server import effective_host
from service.core.settings import Settings
from svc_helpers import ROOT, TINY, make_settings, settings_env, start_worker, stop_process, wait_until, free_port
from svc_helpers import alive as _alive
from svc_helpers import assert_all_stopped as _assert_all_stopped
from svc_helpers import descendants as _children
from svc_helpers import reap as _reap
from svc_helpers import spawn_up as _spawn_up

KEY = "k-http"




@pytest.fixture
def server(tmp_path: Path, sqlite_url: str, redis_url: str) -> Iterator[tuple[str, Settings]]:
    settings = make_settings(tmp_path, sqlite_url, redis_url, api_keys=[KEY])
    port = free_port()
    srv = uvicorn.Server(uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=srv.run, daemon=True)
    thread.start()
    wait_until(lambda: srv.started, timeout=20, what="uvicorn")
    yield f"http://127.0.0.1:{port}", settings
    srv.should_exit = True
    thread.join(timeout=10)


def test_binds_loopback_only_without_keys() -> None:
    assert effective_host(Settings(api_keys=[]), "0.0.0.0") == "127.0.0.1"
    assert effective_host(Settings(api_keys=["k"]), "0.0.0.0") == "0.0.0.0"
    assert effective_host(Settings(api_keys=[]), "::1") == "::1"


def test_submit_and_read_over_http(server: tuple[str, Settings]) -> None:
    url, _ = server
    spec = {"env": "cartpole", "methods": ["casrl"], "seeds": 2}
    with httpx.Client(base_url=url) as http:
        assert http.post("/experiments", json=spec).status_code == 401
        r = http.post("/experiments", json=spec, headers={"Authorization": f"Bearer {KEY}", "Idempotency-Key": "x"})
        assert r.status_code == 201
        again = http.post("/experiments", json=spec, headers={"X-API-Key": KEY, "Idempotency-Key": "x"})
        assert again.status_code == 200 and again.json()["id"] == r.json()["id"]
        assert http.get(f"/experiments/{r.json()['id']}").json()["progress"]["counts"]["queued"] == 2
        assert http.get("/health").json()["status"] == "ok"
        assert "/experiments" in http.get("/openapi.json").json()["paths"]


def cli(*args: str, env: dict[str, str], timeout: float = 150) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout)


@pytest.mark.timeout(200)
def test_cli_submit_wait_and_status(server: tuple[str, Settings], tmp_path: Path) -> None:
    url, settings = server
    spec_file = tmp_path / "spec.yaml"
    spec_file.write_text(yaml.safe_dump({"name": "cli", "env": "cartpole", "methods": ["casrl"], "seeds": 2,
                                         "episodes": 2, "overrides": TINY, "resources": {"threads": 1}}))
    env = settings_env(settings, CASRL_API_URL=url, CASRL_API_KEY=KEY, COLUMNS="200")
    worker = start_worker(settings)
    try:
        done = cli("submit", str(spec_file), "--wait", "--timeout", "120", env=env)
    finally:
        stop_process(worker)
    assert done.returncode == 0, done.stderr[-3000:]
    exp_id = done.stdout.split()[0]
    assert exp_id.startswith("exp_")
    assert "summary" in done.stdout and "casrl" in done.stdout and "2" in done.stdout
    assert "results:" in done.stderr
    status = cli("status", exp_id, env=env, timeout=60)
    assert status.returncode == 0 and "finished" in status.stdout
    listing = cli("status", env=env, timeout=60)
    assert exp_id in listing.stdout
    bad = tmp_path / "bad.yaml"
    bad.write_text("env: cartpole\nmethods: [casrl]\nseeds: 0\n")
    refused = cli("submit", str(bad), env=env, timeout=60)
    assert refused.returncode == 2 and "seeds" in refused.stderr
    more = tmp_path / "more.yaml"  # a third seed, with no worker running: its cost is estimated from the two
    more.write_text(spec_file.read_text().replace("seeds: 2", "seeds: 3"))
    waiting = cli("submit", str(more), env=env, timeout=60)
    again = cli("status", waiting.stdout.split()[0], env=env, timeout=60)
    assert "remaining: 1 unfinished job: about" in again.stdout, again.stdout


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_casrl_up_runs_everything_and_ctrl_c_stops_it(tmp_path: Path) -> None:
    port = free_port()
    up = _spawn_up(tmp_path, "--workers", "1", "--port", str(port))
    url = f"http://127.0.0.1:{port}"
    try:
        def healthy() -> bool:
            try:
                h = httpx.get(f"{url}/health", timeout=2).json()
                return h["status"] == "ok" and h["workers"] >= 1
            except (httpx.HTTPError, ValueError):
                return False

        wait_until(healthy, timeout=90, interval=0.3, what="casrl up to be healthy")
        descendants = _children(up.pid)
        assert len(descendants) >= 3  # embedded redis, API, worker (and maybe its horse)
        spec = {"env": "cartpole", "methods": ["casrl"], "seeds": 1, "episodes": 2, "overrides": TINY}
        exp = httpx.post(f"{url}/experiments", json=spec, timeout=30).json()
        wait_until(lambda: httpx.get(f"{url}/experiments/{exp['id']}").json()["progress"]["status"] == "finished",
                   timeout=120, interval=0.5, what="the job")
        assert (tmp_path / "casrl-data" / "casrl.db").exists()
        assert (tmp_path / "casrl-data" / "artifacts" / "jobs").is_dir()
        up.send_signal(signal.SIGINT)  # Ctrl-C
        assert up.wait(timeout=90) == 0
    finally:
        out = _reap(up)
    _assert_all_stopped(descendants, out)


@pytest.mark.slow
@pytest.mark.timeout(180)
def test_sigterm_during_up_submit_stops_every_child(tmp_path: Path) -> None:
    # no worker: the submitted job stays queued, so `up --submit` is still waiting when TERM arrives
    spec = tmp_path / "spec.yaml"
    spec.write_text(yaml.safe_dump({"env": "cartpole", "methods": ["casrl"], "seeds": 1, "episodes": 1, "overrides": TINY}))
    port = free_port()
    up = _spawn_up(tmp_path, "--workers", "0", "--port", str(port), "--submit", str(spec))
    try:
        wait_until(lambda: (tmp_path / "casrl-data" / "casrl.db").exists() and _healthy(port), timeout=90,
                   interval=0.3, what="casrl up to be serving")
        descendants = _children(up.pid)
        assert descendants  # the embedded redis and the API
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) != 0
    finally:
        out = _reap(up)
    _assert_all_stopped(descendants, out)



@pytest.mark.slow
@pytest.mark.timeout(180)
def test_sigterm_during_up_start_stops_every_child(tmp_path: Path) -> None:
    # TERM while the API is still starting: start-up ends at its next poll and the clean-up stops what had started
    port = free_port()
    up = _spawn_up(tmp_path, "--workers", "1", "--port", str(port))
    try:
        wait_until(lambda: len(_children(up.pid)) >= 2, timeout=60, interval=0.05, what="casrl up's first children")
        descendants = _children(up.pid)
        assert not _healthy(port), "the API answered before the signal: this test needs it still starting"
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60) == 128 + signal.SIGTERM
    finally:
        out = _reap(up)
    assert "casrl up: stopped" in out
    _assert_all_stopped(descendants, out)

def _healthy(port: int) -> bool:
    try:
        return httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False
