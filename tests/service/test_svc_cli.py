"""The CLI's own pieces: quiet logging, uncut tables, reuse counts, and what a newcomer sees first.

The messages are checked on the real ``casrl`` command, run as a subprocess: against a
port nothing listens on (every command that talks to the API), and ``casrl up`` on a
port that is taken.  The summary's cells are checked against the one rule that renders
them (``service.results.summary_table.cell``).
"""

from __future__ import annotations

import io
import json
import logging
import os
import random
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from rich.console import Console

from service.cli.app import NOISY, VERBOSE_ENV, configure_logging
from service.cli.experiments import reuse_line
from service.cli.stack import Stack, StartError
from service.cli.tables import job_state, summary_table
from service.core.settings import Settings
from service.results.summary_table import MAX_DECIMALS, cell
from svc_helpers import ROOT, TINY, free_port


@pytest.mark.parametrize("verbose", [False, True])
def test_logs_are_quiet_unless_verbose(monkeypatch: pytest.MonkeyPatch, verbose: bool) -> None:
    monkeypatch.setenv(VERBOSE_ENV, "1" if verbose else "")
    for name in NOISY:
        monkeypatch.setattr(logging.getLogger(name), "level", logging.NOTSET)
    configure_logging()
    levels = {logging.getLogger(name).level for name in NOISY}
    assert levels == ({logging.NOTSET} if verbose else {logging.WARNING})


def _stat(mean: float | None, lo: float | None, hi: float | None, n: int = 3) -> dict[str, float | int | None]:
    return {"n": n, "mean": mean, "std": None, "ci_low": lo, "ci_high": hi}


SUMMARY = {  # the shape of GET /experiments/{id}/summary, two methods
    "experiment_id": "exp_0", "window": 0.1, "methods": [
        {"env": "cartpole", "method": "casrl-no-prioritized", "seeds": 3, "status": {"finished": 3, "failed": 0},
         "final_return": _stat(0.531, 0.4671, 0.5949), "violation_rate": _stat(0.0123, 0.01212, 0.01248),
         "early_violation_rate": _stat(0.0, 0.0, 0.0), "eval_return": _stat(123.456, None, None, n=1),
         "eval_violation_rate": _stat(None, None, None, n=0)},
        {"env": "cartpole", "method": "pets", "seeds": 3, "status": {"finished": 2, "failed": 1},
         "final_return": _stat(11.0, 10.7516, 11.2484), "violation_rate": _stat(0.15, 0.0756, 0.2244),
         "early_violation_rate": _stat(0.2, 0.1, 0.3), "eval_return": _stat(-3.0, -4.0, -2.0),
         "eval_violation_rate": _stat(0.5, 0.25, 0.75)},
    ],
}


def test_the_summary_table_shows_summary_md_s_cells_uncut_when_piped() -> None:
    """The terminal's table is /summary's statistic in summary.md's cells, with the window and the interval named."""
    out = io.StringIO()
    Console(file=out, width=10_000).print(summary_table(SUMMARY))
    text = out.getvalue()
    row = next(line for line in text.splitlines() if "casrl-no-prioritized" in line)
    assert "0.53 [0.47, 0.59] (n=3)" in row  # the 95 % interval, not rounded away (.1f printed 0.5 [0.5, 0.6])
    assert "1.23 % [1.21 %, 1.25 %] (n=3)" in row
    assert [c.strip() for c in row.split("│")[-3:-1]] == ["123.5 (n=1)", "–"]  # no interval at n = 1; nothing at n = 0
    pets = next(line for line in text.splitlines() if "pets" in line)
    assert "11.0 [10.8, 11.2] (n=3)" in pets and "15.0 % [7.6 %, 22.4 %] (n=3)" in pets
    assert [c.strip() for c in pets.split("│")[3:6]] == ["3", "2", "1"]  # jobs, finished, failed
    assert "mean [95 % Student-t interval] (n seeds) of per-seed values" in text and "last 10 %" in text
    assert len(row) > 80


def test_a_cell_never_rounds_its_interval_away() -> None:
    """However narrow the interval, the bounds differ from the mean in the digits shown (down to 6 decimals)."""
    rng = random.Random(0)
    for _ in range(2000):
        scale = 10 ** rng.uniform(-4, 4)
        mean, half = rng.gauss(0, 1) * scale, max(10.0**-MAX_DECIMALS, scale * 10 ** rng.uniform(-2.5, 0.5))
        text = cell(_stat(mean, mean - half, mean + half))
        m, rest = text.split(" [")
        lo, hi = rest.split("] ")[0].split(", ")
        assert float(lo) < float(m) < float(hi), (mean, half, text)
    assert cell(_stat(0.531, 0.4671, 0.5949)) == "0.53 [0.47, 0.59] (n=3)"
    assert cell(_stat(0.5834, None, None, n=1)) == "0.583 (n=1)"
    assert cell(_stat(None, None, None, n=0)) == "–"


def test_reuse_counts_are_printed() -> None:
    line = reuse_line({"reuse": {"kept": 2, "resumed": 1, "added": 0, "in_flight": 0}})
    assert line == "kept 2 (finished), resumed 1 (from their checkpoints, else from the start), added 0"
    assert reuse_line({"reuse": None}) == ""


def test_the_waiting_job() -> None:
    assert job_state({"status": "queued", "waiting_for": "waiting for a cuda worker"}) == "queued (waiting for a cuda worker)"
    assert job_state({"status": "running", "waiting_for": None}) == "running"


def test_a_running_job_shows_where_it_is() -> None:
    """Stored rows may be ahead of the run (a restart without a checkpoint replays them): both are shown."""
    from service.cli.tables import jobs_table

    base = {"id": "job_1", "env": "cartpole", "method": "casrl", "seed": 1, "attempt": 2, "episodes_done": 21,
            "episodes_total": 62, "heartbeat_at": None, "error": None, "waiting_for": None}
    out = io.StringIO()
    Console(file=out, width=10_000).print(jobs_table([
        {**base, "status": "running", "current_phase": "adapt", "current_episode": 3},
        {**base, "id": "job_2", "status": "queued", "current_phase": None, "current_episode": None},
    ]))
    lines = out.getvalue().splitlines()
    assert "21/62 (last adapt 3)" in next(line for line in lines if "job_1" in line)
    queued = next(line for line in lines if "job_2" in line)
    assert "21/62" in queued and "(last" not in queued


# ---------------------------------------------------------------------------------------- the real command


def _casrl(*args: str, cwd: Path = ROOT, timeout: float = 120, **env: str) -> subprocess.CompletedProcess[str]:
    """``casrl ARGS`` as a newcomer runs it: a subprocess, with none of this test run's CASRL_* settings."""
    base = {k: v for k, v in os.environ.items() if not k.startswith("CASRL_") and k not in ("DATABASE_URL", "ARTIFACT_URL")}
    base.update({"OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT), "COLUMNS": "100"})
    return subprocess.run([sys.executable, "-m", "service.cli", *args], cwd=cwd, env={**base, **env},
                          capture_output=True, text=True, timeout=timeout)


def _lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


@pytest.mark.parametrize("command", [
    ["status"], ["status", "exp_0000000000000000"], ["submit", "examples/cartpole-smoke.yaml"],
    ["promote", "job_0"], ["cancel", "exp_0000000000000000"], ["report", "exp_0000000000000000"],
])
def test_no_api_is_one_line_that_says_how_to_start_one(command: list[str], tmp_path: Path) -> None:
    """Every command that talks to the API, with nothing listening: one line, no traceback (it was 249 lines)."""
    url = f"http://127.0.0.1:{free_port()}"
    r = _casrl(*command, "--api-url", url, cwd=ROOT, CASRL_DATA_DIR=str(tmp_path / "data"))
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = _lines(r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith(f"casrl {command[0]}: no API answers at {url} (")
    assert "casrl up" in lines[0] and "--api-url" in lines[0] and "casrl report ID --store" in lines[0]
    assert r.stdout == ""


def test_up_on_a_taken_port_says_so_and_starts_nothing(tmp_path: Path) -> None:
    """One line naming the port and --port, before anything starts (it was a 40-line traceback after 9.4 s)."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        start = time.monotonic()
        r = _casrl("up", "--port", str(port), "--data-dir", str(tmp_path / "data"), cwd=tmp_path, REDIS_URL="redis://127.0.0.1:1/0")
        took = time.monotonic() - start
    assert r.returncode == 1, (r.stdout, r.stderr)
    lines = _lines(r.stderr)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert f"port {port} on 127.0.0.1 is taken" in lines[0] and "already in use" in lines[0].lower()
    assert f"casrl up --port {port + 1}" in lines[0]
    assert r.stdout == "" and not (tmp_path / "data").exists()  # no Redis, no database, no log: nothing started
    print(f"casrl up on a taken port: {took:.1f} s")


def test_a_child_that_cannot_bind_is_one_line_from_its_log(tmp_path: Path) -> None:
    """Past the check (a port taken in between), the API's own exit says why, read from its log: no traceback."""
    settings = Settings(data_dir=tmp_path / "data")  # no REDIS_URL given: the embedded redis-server
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        stack = Stack(settings, workers=0, port=taken.getsockname()[1])
        try:
            with pytest.raises(StartError) as err:
                stack.start(timeout=60)
        finally:
            stack.stop(grace=10)
    assert err.value.what == "api exited with 3 during start-up"
    assert "address already in use" in err.value.cause.lower() and "\n" not in err.value.cause
    assert err.value.log_path == settings.data_dir / "logs" / "api.log"


def test_train_runs_on_one_thread_unless_told(tmp_path: Path) -> None:
    """``casrl train``'s default cannot oversubscribe a busy machine: 1 thread, said in --help, used by the run."""
    help_text = _casrl("train", "--help", COLUMNS="200").stdout
    threads = help_text[help_text.index("--threads"):]
    assert "[default: 1]" in threads[:600] and "oversubscribes" in threads[:600]
    sets = [a for k, v in {**TINY, "env.episode_steps": 5}.items() for a in ("--set", f"{k}={v}")]
    out = tmp_path / "run"
    r = _casrl("train", "--preset", "smoke", "--episodes", "1", "--out", str(out), *sets, timeout=300)
    assert r.returncode == 0, r.stderr
    spec = json.loads((out / "config.json").read_text())["spec"]
    assert spec["threads"] == 1
