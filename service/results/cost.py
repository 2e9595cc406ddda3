"""What an experiment cost: core-hours per method from every episode's measured wall time.

Sizing a cluster needs what one job of each method costs on one worker.  Each episode
row carries ``wall_s`` (the library's timer around the episode: acting, planning and
learning); a job runs on ``threads`` cores, so its core-seconds are the sum of its
episodes' wall times times its threads.  Episodes a crash replayed are stored once, so
the numbers count each planned episode once (time lost to a crash is not counted).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.results.cache import MetricCache
from service.results.jobs import column_rows, job_groups, read_columns, used_jobs


def cost(session: Session, cache: MetricCache, experiment_id: str, env: str | None = None, include: str = "all") -> dict[str, Any]:
    """Per (env, method): jobs counted, core-hours in all and per phase, and the mean per job."""
    keys = [(p, "wall_s") for p in PHASES]
    jobs, snap = read_columns(session, cache, experiment_id, keys)
    out, total = [], 0.0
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
        out.append({
            "env": group.env, "method": group.method, "status": group.status_counts(), "jobs_timed": int(len(timed)),
            "core_hours": round(hours, 4), "core_hours_by_phase": phases,
            "core_hours_per_job": round(float(timed.mean()) / 3600, 4) if len(timed) else None,
        })
    return {
        "experiment_id": experiment_id,
        "definition": "sum over episodes of the measured episode wall time x the job's threads; each stored episode once",
        "seq": snap.seq,
        "core_hours": round(total, 4),
        "methods": out,
    }
