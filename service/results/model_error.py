"""Model error: one-step MSE in the safe and the unsafe region, per method and phase."""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.results.aggregate import CI_KIND, row_means, spread
from service.results.cache import MetricCache
from service.results.jobs import episode_matrix, job_groups, read_columns, used_jobs

MODEL_ERRORS = ("mse_safe", "mse_unsafe")


def model_error(
    session: Session, cache: MetricCache, experiment_id: str, env: str | None = None, include: str = "all"
) -> dict[str, Any]:
    """One-step MSE in the safe and the unsafe region, per method and phase, across seeds."""
    keys = [(p, m) for p in PHASES for m in MODEL_ERRORS]
    jobs, snap = read_columns(session, cache, experiment_id, keys)
    out = []
    for group in job_groups(jobs, env, None, include):
        used = used_jobs(group, include)
        phases: dict[str, Any] = {}
        for phase in PHASES:
            entry: dict[str, Any] = {}
            for name in MODEL_ERRORS:
                m = episode_matrix(snap.columns[(phase, name)], snap, used)
                if not m.shape[1]:
                    continue
                per_seed = row_means(m, 0, m.shape[1])
                entry[name] = {**spread(per_seed.tolist()).as_dict(), "episodes": int(np.isfinite(m).sum())}
            if entry:
                phases[phase] = entry
        out.append({"env": group.env, "method": group.method, "status": group.status_counts(), "phases": phases})
    return {
        "experiment_id": experiment_id,
        "definition": (
            "one-step prediction MSE of the method's model on safe / unsafe transitions, with a causal context, "
            "before the method learns from the episode; per seed the mean over its episodes with a value "
            "(null where an episode had no transition of that kind or the method has no model), then across seeds"
        ),
        "ci": CI_KIND,
        "seq": snap.seq,
        "methods": out,
    }
