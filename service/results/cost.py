"""What an experiment cost, and what is left: core-hours per method from every episode's measured wall time.

Sizing a cluster needs what one job of each method costs on one worker.  Each episode
row carries ``wall_s`` (the library's timer around the episode: acting, planning and
learning); a job runs on ``threads`` cores, so its core-seconds are the sum of its
episodes' wall times times its threads.  Episodes a crash replayed are stored once, so
the numbers count each planned episode once (time lost to a crash is not counted).

What is left is estimated from what is done, phase by phase, because an episode's cost
depends on its phase (a cart-pole CASRL job spends about 7 % of its time on 15
pre-training episodes, 54 % on 20 adaptive and 39 % on 27 evaluation ones).  The
method's finished jobs give the episodes a complete run has in each phase and their
mean core-seconds per episode there; an unfinished job (queued, running, cancelled or
failed, all of which a resubmission resumes) still needs, per phase, its missing
episodes times that mean.  A method with no finished job has no estimate (``None``),
and the totals say how many jobs they leave out.  A job's remainder in *wall* hours is
its core-hours over its threads; on ``W`` one-job workers the wall time is at least the
larger of the longest job's wall remainder and the sum of the wall remainders over
``W`` (:func:`wall_hours_at_least`), for a user deciding what fits before a stop.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.core.queries import JobState
from service.results.cache import MetricCache, Snapshot
from service.results.jobs import column_rows, job_groups, read_columns, used_jobs

REMAINING_DEFINITION = (
    "per unfinished job and phase: the episodes a finished job of its method has there, less those stored, "
    "times the finished jobs' mean core-seconds per episode of that phase; null where the method has no finished job. "
    "Wall hours: core-hours over the job's threads"
)


def job_threads(job: JobState) -> int:
    return max(1, int((job.run_spec or {}).get("threads") or 1))


def phase_costs(jobs: list[JobState], snap: Snapshot) -> tuple[np.ndarray, np.ndarray]:
    """Per job and phase (in ``PHASES`` order): stored core-seconds and stored timed episodes."""
    threads = np.array([job_threads(j) for j in jobs], dtype=float)
    core, count = np.zeros((len(jobs), len(PHASES))), np.zeros((len(jobs), len(PHASES)))
    for k, phase in enumerate(PHASES):
        rows, v = column_rows(snap.columns[(phase, "wall_s")], snap, jobs)
        ok = np.isfinite(v.value)
        np.add.at(core[:, k], rows[ok], v.value[ok] * threads[rows[ok]])
        np.add.at(count[:, k], rows[ok], 1.0)
    return core, count


def remaining(jobs: list[JobState], core: np.ndarray, count: np.ndarray) -> dict[str, Any]:
    """The method's cost per finished job and what its unfinished jobs still need (see the module docstring)."""
    done = [i for i, j in enumerate(jobs) if j.status == "finished" and core[i].sum() > 0]
    open_jobs = [i for i, j in enumerate(jobs) if j.status != "finished"]
    if not done:
        return {"core_hours_per_finished_job": None, "jobs_unfinished": len(open_jobs),
                "core_hours_remaining": None if open_jobs else 0.0, "job_hours_remaining": None if open_jobs else 0.0,
                "longest_job_remaining_h": None if open_jobs else 0.0}
    planned = count[done].mean(axis=0)  # a finished job stored every planned episode
    per_episode = core[done].sum(axis=0) / np.maximum(count[done].sum(axis=0), 1.0)
    left_core = [float((np.maximum(planned - count[i], 0.0) * per_episode).sum()) / 3600 for i in open_jobs]
    left_wall = [c / job_threads(jobs[i]) for c, i in zip(left_core, open_jobs)]
    return {
        "core_hours_per_finished_job": round(float(core[done].sum(axis=1).mean()) / 3600, 4),
        "jobs_unfinished": len(open_jobs),
        "core_hours_remaining": round(sum(left_core), 4),
        "job_hours_remaining": round(sum(left_wall), 4),
        "longest_job_remaining_h": round(max(left_wall, default=0.0), 4),
    }


def wall_hours_at_least(job_hours_remaining: float, longest_job_h: float, workers: int) -> float:
    """A lower bound on the wall time to finish on ``workers`` one-job workers (jobs do not split)."""
    return max(longest_job_h, job_hours_remaining / max(1, workers))


def cost(session: Session, cache: MetricCache, experiment_id: str, env: str | None = None, include: str = "all") -> dict[str, Any]:
    """Per (env, method): jobs counted, core-hours in all and per phase, the mean per job, and what is left."""
    keys = [(p, "wall_s") for p in PHASES]
    jobs, snap = read_columns(session, cache, experiment_id, keys)
    out, total = [], 0.0
    left = {"core_hours_remaining": 0.0, "job_hours_remaining": 0.0, "longest_job_remaining_h": 0.0}
    unfinished = unestimated = 0
    for group in job_groups(jobs, env, None, include):
        core, count = phase_costs(group.jobs, snap)
        used = {j.id for j in used_jobs(group, include)}
        mine = np.array([j.id in used for j in group.jobs], dtype=bool)
        per_job = core[mine].sum(axis=1)
        timed = per_job[per_job > 0]
        hours = float(per_job.sum()) / 3600
        total += hours
        phases = {p: round(float(core[mine, k].sum()) / 3600, 4) for k, p in enumerate(PHASES) if count[mine, k].sum() > 0}
        rest = remaining(group.jobs, core, count)
        unfinished += rest["jobs_unfinished"]
        if rest["core_hours_remaining"] is None:
            unestimated += rest["jobs_unfinished"]
        else:
            left["core_hours_remaining"] += rest["core_hours_remaining"]
            left["job_hours_remaining"] += rest["job_hours_remaining"]
            left["longest_job_remaining_h"] = max(left["longest_job_remaining_h"], rest["longest_job_remaining_h"])
        out.append({
            "env": group.env, "method": group.method, "status": group.status_counts(), "jobs_timed": int(len(timed)),
            "core_hours": round(hours, 4), "core_hours_by_phase": phases,
            "core_hours_per_job": round(float(timed.mean()) / 3600, 4) if len(timed) else None,
            **rest,
        })
    return {
        "experiment_id": experiment_id,
        "definition": "sum over episodes of the measured episode wall time x the job's threads; each stored episode once",
        "remaining_definition": REMAINING_DEFINITION,
        "seq": snap.seq,
        "core_hours": round(total, 4),
        **{k: round(v, 4) for k, v in left.items()},
        "jobs_unfinished": unfinished,
        "jobs_unestimated": unestimated,
        "methods": out,
    }
