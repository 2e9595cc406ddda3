"""What an experiment cost: core-hours per method from every episode's measured wall time.

Sizing a cluster needs what one job of each method costs on one worker.  Each episode
row carries ``wall_s`` (the library's timer around the episode: acting, planning and
learning); a job runs on ``threads`` cores, so its core-seconds are the sum of its
episodes' wall times times its threads.  Episodes a crash replayed are stored once, so
the numbers count each planned episode once (time lost to a crash is not counted).

What is left is estimated from what is done: an unfinished job (queued, running,
cancelled or failed, all of which a resubmission resumes) still needs the mean cost of
its method's finished jobs times the share of its planned episodes not yet stored.  A
method with no finished job has no estimate (``None``), and the totals say how many
jobs they leave out.  Wall time on ``W`` workers is at least the larger of the longest
job's remainder and the total over ``W`` (jobs do not split across workers): that is
what :func:`wall_hours_at_least` gives, for a user deciding what fits before a stop.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.results.cache import MetricCache
from service.core.queries import JobState
from service.results.jobs import column_rows, job_groups, read_columns, used_jobs


def cost(session: Session, cache: MetricCache, experiment_id: str, env: str | None = None, include: str = "all") -> dict[str, Any]:
    """Per (env, method): jobs counted, core-hours in all and per phase, and the mean per job."""
    keys = [(p, "wall_s") for p in PHASES]
    jobs, snap = read_columns(session, cache, experiment_id, keys)
    out, total = [], 0.0
    remaining, longest, unfinished, unestimated = 0.0, 0.0, 0, 0
    for group in job_groups(jobs, env, None, include):
        used = used_jobs(group, include)
        threads = np.array([max(1, int((j.run_spec or {}).get("threads") or 1)) for j in used], dtype=float)
        per_job = np.zeros(len(used))
        phases: dict[str, float] = {}
        for phase in PHASES:
            rows, v = column_rows(snap.columns[(phase, "wall_s")], snap, used)
            ok = np.isfinite(v.value)
            core_s = v.value[ok] * threads[rows[ok]]
            np.add.at(per_job, rows[ok], core_s)
            if len(core_s):
                phases[phase] = round(float(core_s.sum()) / 3600, 4)
        timed = per_job[per_job > 0]
        hours = float(per_job.sum()) / 3600
        total += hours
        left = _remaining(group.jobs, per_job_finished_h(used, per_job))
        unfinished += left["jobs_unfinished"]
        unestimated += left["jobs_unfinished"] if left["core_hours_remaining"] is None else 0
        remaining += left["core_hours_remaining"] or 0.0
        longest = max(longest, left["longest_job_remaining_h"] or 0.0)
        out.append({
            "env": group.env, "method": group.method, "status": group.status_counts(), "jobs_timed": int(len(timed)),
            "core_hours": round(hours, 4), "core_hours_by_phase": phases,
            "core_hours_per_job": round(float(timed.mean()) / 3600, 4) if len(timed) else None,
            **left,
        })
    return {
        "experiment_id": experiment_id,
        "definition": "sum over episodes of the measured episode wall time x the job's threads; each stored episode once",
        "remaining_definition": REMAINING_DEFINITION,
        "seq": snap.seq,
        "core_hours": round(total, 4),
        "core_hours_remaining": round(remaining, 4),
        "jobs_unfinished": unfinished,
        "jobs_unestimated": unestimated,
        "longest_job_remaining_h": round(longest, 4),
        "methods": out,
    }


REMAINING_DEFINITION = (
    "per unfinished job: its method's mean core-hours per finished job x the share of its planned episodes not yet stored; "
    "null where the method has no finished job"
)


def per_job_finished_h(used: list[JobState], per_job_s: np.ndarray) -> float | None:
    """Mean core-hours of the finished jobs among ``used`` (``per_job_s`` is aligned with ``used``)."""
    done = [s for j, s in zip(used, per_job_s) if j.status == "finished" and s > 0]
    return float(np.mean(done)) / 3600 if done else None


def _remaining(jobs: list[JobState], per_finished_h: float | None) -> dict[str, Any]:
    open_jobs = [j for j in jobs if j.status != "finished"]
    if per_finished_h is None:
        return {"core_hours_per_finished_job": None, "jobs_unfinished": len(open_jobs),
                "core_hours_remaining": None if open_jobs else 0.0, "longest_job_remaining_h": None}
    left = [per_finished_h * max(0.0, 1.0 - j.episodes_done / j.episodes_total) if j.episodes_total else per_finished_h
            for j in open_jobs]
    return {"core_hours_per_finished_job": round(per_finished_h, 4), "jobs_unfinished": len(open_jobs),
            "core_hours_remaining": round(sum(left), 4), "longest_job_remaining_h": round(max(left, default=0.0), 4)}


def wall_hours_at_least(core_hours_remaining: float, longest_job_h: float, workers: int) -> float:
    """A lower bound on the wall time to finish on ``workers`` one-job workers."""
    return max(longest_job_h, core_hours_remaining / max(1, workers))
