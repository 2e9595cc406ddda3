"""The CLI's tables: experiments, jobs, and the per-method summary (``/summary``'s statistics)."""

from __future__ import annotations

from typing import Any

from rich.table import Table

from service.results.cost import wall_hours_at_least
from service.results.summary_table import CELL_KIND, column_headers, method_cells


def summary_title(summary: dict[str, Any]) -> str:
    """What the cells are and over which episodes: the caption ``summary.md`` and the dashboard carry too."""
    w = f"{100 * summary['window']:g} %"
    return (f"summary: {CELL_KIND}; return over the last {w} of the planned adaptive episodes, "
            f"early violations over the first {w}")


def summary_table(summary: dict[str, Any]) -> Table:
    """Per (env, method): job outcomes and ``GET /experiments/{id}/summary``'s statistics.

    The cells are :func:`service.results.summary_table.cell`'s, the same strings as
    ``summary.md`` and the dashboard, so the terminal never shows a statistic of its own
    (it used to print mean ± std of each job's whole-phase mean, a third number for the
    same experiment).
    """
    table = Table(title=summary_title(summary))
    for col in ("env", "method", "jobs", "finished", "failed", *column_headers(summary["window"])):
        table.add_column(col)
    for m in summary["methods"]:
        status = m.get("status") or {}
        table.add_row(m["env"], m["method"], str(m["seeds"]), str(status.get("finished", 0)), str(status.get("failed", 0)),
                      *method_cells(m))
    return table


def experiments_table(page: dict[str, Any]) -> Table:
    table = Table(title=f"experiments ({page['total']})")
    table.add_column("id", no_wrap=True)
    for col in ("name", "created", "jobs", "status", "progress"):
        table.add_column(col)
    for e in page["items"]:
        p = e["progress"]
        table.add_row(e["id"], e["name"], e["created_at"][:19], str(e["job_count"]), p["status"], f"{p['fraction']:.0%}")
    return table


def job_state(job: dict[str, Any]) -> str:
    """The job's status, with why a queued job is not starting (``waiting for a cuda worker``)."""
    waiting = job.get("waiting_for")
    return f"{job['status']} ({waiting})" if job["status"] == "queued" and waiting else job["status"]


def jobs_table(jobs: list[dict[str, Any]]) -> Table:
    table = Table()
    table.add_column("job", no_wrap=True)
    for col in ("env", "method", "seed", "status", "attempt", "episodes", "heartbeat", "error"):
        table.add_column(col)
    for j in jobs:
        episodes = f"{j['episodes_done']}/{j['episodes_total']}" if j.get("episodes_total") else str(j["episodes_done"])
        if j["status"] == "running" and j.get("current_phase"):
            # stored rows count what any attempt wrote; a job restarted without a checkpoint replays them
            episodes += f" (last {j['current_phase']} {j.get('current_episode') or 0})"  # 0-based, as stored
        if j.get("record_mended"):  # a retry's replay diverged: its rows replaced the stored ones from there on
            episodes += f" (mended, {j.get('superseded_rows', 0)} rows archived)"
        table.add_row(j["id"], j["env"], j["method"], str(j["seed"]), job_state(j), str(j["attempt"]), episodes,
                      (j.get("heartbeat_at") or "")[11:19], (j.get("error") or "")[:60])
    return table


def remaining_line(cost: dict[str, Any], workers: int) -> str:
    """What is left in core-hours and, on the live workers, at least how long (``/cost``'s estimate)."""
    n, left, skipped = cost["jobs_unfinished"], cost["core_hours_remaining"], cost["jobs_unestimated"]
    if not n:
        return "remaining: nothing (every job finished)"
    parts = []
    if n > skipped:
        parts.append(f"about {left:.2f} core-h for {n - skipped}")
        if workers:
            at_least = wall_hours_at_least(cost["job_hours_remaining"], cost["longest_job_remaining_h"], workers)
            parts[-1] += f", at least {at_least:.2f} h on the {workers} live worker{'s' if workers != 1 else ''}"
    if skipped:
        parts.append(f"{skipped} without an estimate (no finished job of their method yet)")
    return f"remaining: {n} unfinished job{'s' if n != 1 else ''}: " + "; ".join(parts)
