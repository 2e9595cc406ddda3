"""The CLI's own pieces: quiet logging, uncut tables, reuse counts (no services needed)."""

from __future__ import annotations

import io
import logging

import pytest
from rich.console import Console

from service.cli.app import NOISY, VERBOSE_ENV, configure_logging
from service.cli.experiments import reuse_line
from service.cli.tables import job_state, mean_std, summary_table


@pytest.mark.parametrize("verbose", [False, True])
def test_logs_are_quiet_unless_verbose(monkeypatch: pytest.MonkeyPatch, verbose: bool) -> None:
    monkeypatch.setenv(VERBOSE_ENV, "1" if verbose else "")
    for name in NOISY:
        monkeypatch.setattr(logging.getLogger(name), "level", logging.NOTSET)
    configure_logging()
    levels = {logging.getLogger(name).level for name in NOISY}
    assert levels == ({logging.NOTSET} if verbose else {logging.WARNING})


def test_the_summary_table_is_not_cut_when_piped() -> None:
    jobs = [{"env": "cartpole", "method": "casrl-no-prioritized", "status": "finished",
             "summary": {"adapt": {"return": 123.456, "violation_rate": 0.0123}, "eval": {"return": 99.9, "violation_rate": 0.5}}}]
    out = io.StringIO()
    Console(file=out, width=10_000).print(summary_table(jobs * 3))
    row = next(line for line in out.getvalue().splitlines() if "casrl-no-prioritized" in line)
    assert "123 ± 0" in row and "0.5" in row and len(row) > 80


def test_reuse_counts_are_printed() -> None:
    line = reuse_line({"reuse": {"kept": 2, "resumed": 1, "added": 0, "in_flight": 0}})
    assert line == "kept 2 (finished), resumed 1 (from their checkpoints, else from the start), added 0"
    assert reuse_line({"reuse": None}) == ""


def test_one_mean_std_and_the_waiting_job() -> None:
    assert (mean_std([]), mean_std([1.0]), mean_std([1.0, 3.0, None])) == ("-", "1", "2 ± 1.4")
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
