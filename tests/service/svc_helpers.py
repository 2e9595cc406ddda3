"""Helpers shared by the service tests (imported as a plain module; no package here,
so that this folder never shadows the real ``service`` package)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from service.settings import Settings

ROOT = Path(__file__).resolve().parents[2]

#: a tiny real run: 1 pretrain + 2 adapt + 1 eval episode of 10 steps
TINY = {
    "env.episode_steps": 10,
    "pretrain.random_episodes": 1,
    "pretrain.mpc_episodes": 0,
    "eval.grid_size": 1,
}


def make_settings(tmp_path: Path, db_url: str, redis_url: str, **extra: object) -> Settings:
    values: dict[str, object] = {
        "data_dir": tmp_path / "data",
        "redis_url": redis_url,
        "database_url": db_url,
        "artifact_url": str(tmp_path / "artifacts"),
        "heartbeat_s": 0.3,
        "control_poll_s": 0.2,
        "reaper_timeout_s": 3.0,
        "reaper_interval_s": 0.5,
        "api_reaper": False,
        "worker_threads": 1,
    }
    values.update(extra)
    return Settings(**values)


def settings_env(settings: Settings, **extra: str) -> dict[str, str]:
    """The environment a worker subprocess needs to share ``settings``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASRL_") and k not in ("REDIS_URL", "DATABASE_URL", "ARTIFACT_URL")}
    env.update(
        {
            "REDIS_URL": settings.redis_url,
            "DATABASE_URL": settings.resolved_database_url,
            "ARTIFACT_URL": settings.resolved_artifact_url,
            "CASRL_DATA_DIR": str(settings.data_dir),
            "CASRL_HEARTBEAT_S": str(settings.heartbeat_s),
            "CASRL_CONTROL_POLL_S": str(settings.control_poll_s),
            "CASRL_REAPER_TIMEOUT_S": str(settings.reaper_timeout_s),
            "CASRL_REAPER_INTERVAL_S": str(settings.reaper_interval_s),
            "CASRL_WORKER_THREADS": "1",
            "CASRL_MAX_ATTEMPTS": str(settings.max_attempts),
            "CASRL_RUNNER": settings.runner,
            "OMP_NUM_THREADS": "1",
            "PYTHONPATH": os.pathsep.join([str(ROOT), str(Path(__file__).resolve().parent), os.environ.get("PYTHONPATH", "")]),
        }
    )
    env.update(extra)
    return env


def start_worker(settings: Settings, *args: str, **env: str) -> subprocess.Popen:
    """A real ``casrl worker`` process (a forking RQ worker) in its own session."""
    return subprocess.Popen(
        [sys.executable, "-m", "service.cli", "worker", *args],
        cwd=ROOT,
        env=settings_env(settings, **env),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def wait_until(predicate, timeout: float = 60.0, interval: float = 0.1, what: str = "condition"):  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(interval)


def stop_process(proc: subprocess.Popen, timeout: float = 30.0) -> str:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    out = proc.stdout.read().decode(errors="replace") if proc.stdout else ""
    return out


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
