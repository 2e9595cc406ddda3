"""Helpers shared by the service tests (imported as a plain module; no package here,
so that this folder never shadows the real ``service`` package)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from service.core.settings import Settings

ROOT = Path(__file__).resolve().parents[2]

#: a tiny real run: 1 pretrain + 2 adapt + 1 eval episode of 10 steps
TINY = {
    "env.episode_steps": 10,
    "pretrain.random_episodes": 1,
    "pretrain.mpc_episodes": 0,
    "eval.grid_size": 1,
}


def require_or_skip(reason: str) -> None:
    """Skips, unless ``CASRL_REQUIRE_SERVICES=1`` (CI): then a missing service fails the test."""
    if os.environ.get("CASRL_REQUIRE_SERVICES") == "1":
        pytest.fail(f"{reason} (CASRL_REQUIRE_SERVICES=1: required services must be present)")
    pytest.skip(reason)


def lease_redis_db(base_url: str, ttl_s: int = 6 * 3600):  # type: ignore[no-untyped-def]
    """Leases a Redis db (1-15) for one test run: ``(url, release)``.

    The lease is a key in db 0 set with NX, so concurrent runs on one Redis pick
    different dbs; it expires on its own if a run dies without releasing it.
    """
    import redis

    client = redis.Redis.from_url(base_url)
    client.ping()
    stem = base_url.rsplit("/", 1)[0] if base_url.count("/") >= 3 else base_url
    for n in range(1, 16):
        key = f"casrl-test-lease:{n}"
        if client.set(key, str(os.getpid()), nx=True, ex=ttl_s):
            return f"{stem}/{n}", lambda key=key: client.delete(key)
    raise RuntimeError("all Redis dbs 1-15 are leased by other test runs")


def rq_queue(settings: Settings, name: str = "cpu"):  # type: ignore[no-untyped-def]
    """The RQ queue ``name`` of the store ``settings`` name (queue names are namespaced)."""
    from service.core.queue import JobQueue

    return JobQueue.from_settings(settings).queue(name)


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


def spawn_logged(args: list[str], env: dict[str, str], log_path: Path | None = None, **kw: object) -> subprocess.Popen:
    """A child process whose output goes to a file (never an undrained pipe): ``proc.log_path``."""
    import tempfile

    if log_path is None:
        fd, name = tempfile.mkstemp(prefix="casrl-child-", suffix=".log")
        os.close(fd)
        log_path = Path(name)
    with open(log_path, "ab") as out:
        proc = subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT, **kw)  # type: ignore[call-overload]
    proc.log_path = log_path  # type: ignore[attr-defined]
    return proc


def read_log(proc: subprocess.Popen) -> str:
    path = getattr(proc, "log_path", None)
    if path is None:
        return ""
    try:
        return Path(path).read_text(errors="replace")
    except OSError:
        return ""


def start_worker(settings: Settings, *args: str, **env: str) -> subprocess.Popen:
    """A real ``casrl worker`` process (a forking RQ worker) in its own session."""
    return spawn_logged(
        [sys.executable, "-m", "service.cli", "worker", *args],
        settings_env(settings, **env),
        cwd=ROOT,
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
    return read_log(proc)


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def descendants(pid: int) -> list[int]:
    """Every descendant of ``pid`` (via /proc), so we can check none is left running."""
    parents: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                stat = Path(f"/proc/{entry}/stat").read_text()
                parents[int(entry)] = int(stat.rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                continue
    found, frontier = [], [pid]
    while frontier:
        p = frontier.pop()
        kids = [c for c, pp in parents.items() if pp == p]
        found += kids
        frontier += kids
    return found


def alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def spawn_up(cwd: Path, *args: str, **extra_env: str) -> subprocess.Popen:
    """``casrl up ARGS`` in ``cwd``, output in ``cwd/up.log``.

    REDIS_URL names a port nothing answers on, so it starts its embedded Redis; an
    empty value in ``extra_env`` removes that variable.
    """
    env = {k: v for k, v in os.environ.items() if not k.startswith("CASRL_") and k not in ("DATABASE_URL", "ARTIFACT_URL")}
    env.update({"REDIS_URL": "redis://127.0.0.1:1/0", "OMP_NUM_THREADS": "1", "CASRL_WORKER_THREADS": "1",
                "PYTHONPATH": os.pathsep.join([str(ROOT), str(Path(__file__).resolve().parent)])})
    env.update(extra_env)
    env = {k: v for k, v in env.items() if v != ""}
    # its own process group: a failing test can take down the whole stack, not just `casrl up`
    proc = spawn_logged([sys.executable, "-m", "service.cli", "up", *args], env, cwd / "up.log", cwd=cwd,
                        start_new_session=True)
    proc.own_group = True  # type: ignore[attr-defined]
    return proc


def reap(proc: subprocess.Popen) -> str:
    """Stops a child and, when it leads its own process group (``spawn_up``), all that group.

    A stack still up (the test failed part-way) gets SIGTERM first, so it stops what it
    started; whatever is left in the group is then killed, so no worker or horse outlives
    the test to compete with the next one for the cores.
    """
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if getattr(proc, "own_group", False):
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # the group outlives its leader while any member lives
        except ProcessLookupError:
            pass  # the group is already empty
    return read_log(proc)


def assert_all_stopped(pids: list[int], out: str) -> None:
    time.sleep(0.5)
    assert not [p for p in pids if alive(p)], out[-3000:]
    assert "stopped" in out
