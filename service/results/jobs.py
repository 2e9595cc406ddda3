"""Which jobs an answer is about, and what their rows say: the shared part of every result.

Every answer (``curves``, ``heatmap``, ``model_error``, ``summary``) works on partial
data: a running job contributes the episodes it has written, a failed or cancelled one
what it wrote before it stopped, and every answer says so (per-method job states, n
per point, ``notes``).  Planned episodes come from the job row's resolved config.
All spreads are across seeds (see :mod:`service.results.aggregate`).
"""

from __future__ import annotations

import json
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from casrl.run import PHASES
from service.core import queries
from service.core.models import JOB_STATUSES
from service.core.queries import JobState
from service.results.aggregate import seed_matrix
from service.results.cache import ColumnView, MetricCache, Snapshot
from service.results.ceiling import CEILING_METRICS, FEASIBLE_MIN, derive

INCLUDE = ("all", "finished")
DEFAULT_WINDOW = 0.1


class ResultError(ValueError):
    """A request the data cannot answer (HTTP 422); ``NotFound`` for a missing experiment."""


class NotFound(LookupError):
    pass


def job_config(job: JobState) -> Any:
    """The job's resolved ``casrl.Config``, as its row stores it.

    Older rows without one have their RunSpec resolved by this library.
    """
    from casrl.config import Config

    from service.core.contract import resolved_config

    return Config.model_validate(job.config if job.config is not None else resolved_config(job.run_spec))


def planned_adapt_episodes(job: JobState) -> int:
    if job.config is not None:
        return int(job.config.get("adapt_episodes", 0))
    try:
        return int(job_config(job).adapt_episodes)
    except Exception:  # noqa: BLE001 - a stored spec the library no longer accepts: use what was written
        return 0


def schedule_key(job: JobState, phase: str) -> str:
    """What decides a job's episodes of ``phase`` (adapt or eval) besides its seed.

    ``casrl.run.build_schedule`` draws every episode's disturbance and start state from
    the seed, the phase and the episode's index alone, so jobs with equal keys face the
    same episodes at the same seed and their per-seed values pair up.  Adaptive
    statistics also depend on the budget (the final window is its last 10 %), so the
    adapt key holds ``adapt_episodes``; the eval key holds only the evaluation fields
    that decide its episodes.  The environment's settings belong to both.
    """
    try:
        c = job_config(job)
    except Exception:  # noqa: BLE001 - a stored spec the library no longer accepts: pairs with nothing
        return f"unknown:{job.id}"
    if phase == "adapt":
        parts: dict[str, Any] = {"adapt_episodes": c.adapt_episodes}
    elif c.eval.mode == "grid":
        parts = {"grid_size": c.eval.grid_size, "grid_axes": c.eval.grid_axes, "episodes_per_cell": c.eval.episodes_per_cell}
    else:
        parts = {"sample_episodes": c.eval.sample_episodes}
    return json.dumps({"env_name": job.env, "env": c.env.model_dump(mode="json"), "phase": phase, **parts},
                      sort_keys=True, default=str)


@dataclass
class Group:
    env: str
    method: str
    jobs: list[JobState]

    @property
    def label(self) -> str:
        return self.method

    def status_counts(self) -> dict[str, int]:
        c = Counter(j.status for j in self.jobs)
        return {s: int(c.get(s, 0)) for s in JOB_STATUSES}


def job_groups(jobs: list[JobState], env: str | None, method: str | None, include: str) -> list[Group]:
    if include not in INCLUDE:
        raise ResultError(f"include must be one of {INCLUDE}, got {include!r}")
    out: dict[tuple[str, str], Group] = {}
    for j in jobs:
        if (env is not None and j.env != env) or (method is not None and j.method != method):
            continue
        out.setdefault((j.env, j.method), Group(j.env, j.method, [])).jobs.append(j)
    if method is not None and not out:
        raise ResultError(f"no jobs of method {method!r}" + (f" on {env!r}" if env else ""))
    if env is not None and not out:
        raise ResultError(f"no jobs on environment {env!r}")
    return list(out.values())


def used_jobs(group: Group, include: str) -> list[JobState]:
    return [j for j in group.jobs if include == "all" or j.status == "finished"]


def read_columns(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    keys: Iterable[tuple[str, str]],
    feasible_min: float = FEASIBLE_MIN,
) -> tuple[list[JobState], Snapshot]:
    """The jobs and a consistent snapshot of the ``(phase, metric)`` columns.

    The ceiling metrics (``oracle_return``, ``regret``, ``normalized_return``) are derived
    here from the phase's ``return`` column (:mod:`service.results.ceiling`); their
    episode counts land in ``Snapshot.ceiling``.
    """
    keys = list(dict.fromkeys(keys))
    derived = {phase for phase, name in keys if name in CEILING_METRICS}
    stored = [k for k in keys if k[1] not in CEILING_METRICS] + [(p, "return") for p in sorted(derived)]
    snap = cache.read(session, experiment_id, stored)
    if snap is None:
        raise NotFound(experiment_id)
    jobs = queries.job_states(session, experiment_id)
    if derived:
        columns, counts = dict(snap.columns), dict(snap.ceiling)
        for phase in sorted(derived):
            views, counts[phase] = derive(snap.columns[(phase, "return")], jobs, snap.job_index, phase, feasible_min)
            columns.update({(phase, name): v for name, v in views.items()})
        snap = replace(snap, columns=columns, ceiling=counts)
    return jobs, snap


def column_rows(view: ColumnView, snap: Snapshot, jobs: list[JobState]) -> tuple[np.ndarray, ColumnView]:
    """The column restricted to ``jobs``: (row of each value in ``jobs``, the values)."""
    lookup = np.full(max(len(snap.job_index), 1), -1, dtype=np.int64)
    for row, j in enumerate(jobs):
        code = snap.job_index.get(j.id)
        if code is not None:
            lookup[code] = row
    rows = lookup[view.job] if len(view.job) else np.empty(0, dtype=np.int64)
    keep = rows >= 0
    return rows[keep], ColumnView(view.job[keep], view.episode[keep], view.cell[keep], view.value[keep])


def episode_matrix(view: ColumnView, snap: Snapshot, jobs: list[JobState], min_width: int = 0) -> np.ndarray:
    """The column as a NaN-filled ``(jobs, episodes)`` matrix, at least ``min_width`` episodes wide
    (the planned episodes, so a seed that has written fewer still has its row's full width)."""
    rows, v = column_rows(view, snap, jobs)
    width = max(min_width, int(v.episode.max()) + 1 if len(v.episode) else 0)
    return seed_matrix(rows, v.episode, v.value, (len(jobs), width))


def job_detail(job: JobState, episodes: np.ndarray) -> dict[str, Any]:
    return {
        "id": job.id,
        "seed": job.seed,
        "status": job.status,
        "episodes": int(episodes.size),
        "last_episode": int(episodes.max()) if episodes.size else None,
        "error": job.error,
    }


def check_phase(phase: str) -> None:
    if phase not in PHASES:
        raise ResultError(f"phase must be one of {PHASES}, got {phase!r}")
