"""Results of an experiment, computed from the store: curves, heatmaps, model error, summary.

Each function takes a read session and the process's :class:`MetricCache` and returns
a JSON-ready dict; the routes serve them, the figures draw them, the CLI saves them.
They work on partial data: a running job contributes the episodes it has written, a
failed or cancelled one what it wrote before it stopped, and every answer says so
(per-method job states, n per point, ``notes``).

Definitions (also in ``docs/service.md``):

* **final return**: per seed, the mean return over the last ``ceil(window · E)``
  adaptive episodes (at least 1), ``E`` the planned number of adaptive episodes; a
  seed counts once it has written at least one episode of that window.
* **violation rate**: per seed, the mean per-episode violation rate (unsafe steps /
  steps) over all the adaptive episodes it has written.
* **early violation rate**: the same over the first ``ceil(window · E)`` adaptive
  episodes: the safety cost of adapting, which CASRL aims to keep low.
* **eval return / violation rate**: per seed, the mean over its evaluation episodes.

All spreads are across seeds (see :mod:`service.results.aggregate`).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.results.aggregate import CI_KIND, band, cell_means, complete_through, row_means, seed_matrix, spread, tolist, window_size
from service.results.cache import ColumnView, MetricCache, Snapshot
from service.core import queries
from service.core.models import JOB_STATUSES, PHASES
from service.core.queries import JobState

INCLUDE = ("all", "finished")
MODEL_ERRORS = ("mse_safe", "mse_unsafe")
DEFAULT_WINDOW = 0.1


class ResultError(ValueError):
    """A request the data cannot answer (HTTP 422); ``NotFound`` for a missing experiment."""


class NotFound(LookupError):
    pass


# ----------------------------------------------------------------------------- configuration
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


@dataclass(frozen=True)
class Grid:
    """An evaluation grid: per-parameter values, and each cell id's index per parameter."""

    env: str
    names: tuple[str, ...]
    values: dict[str, list[float]]
    cells: dict[str, tuple[int, ...]]
    space: Any


def grid_for(job: JobState) -> Grid:
    """The job's evaluation grid, rebuilt by the library from its configuration."""
    from casrl.registry import disturbance_space

    try:
        cfg = job_config(job)
    except Exception as exc:  # noqa: BLE001 - a stored spec this library version rejects
        raise ResultError(f"cannot rebuild the evaluation grid of {job.method} on {job.env}: {exc}") from exc
    if cfg.eval.mode != "grid":
        raise ResultError(f"{job.method} on {job.env} evaluates on sampled parameters (eval.mode={cfg.eval.mode!r}): no grid")
    space = disturbance_space(job.env)
    cells = space.grid(cfg.eval.grid_size, cfg.eval.grid_axes)
    values: dict[str, dict[int, float]] = {n: {} for n in space.names}
    for cell in cells:
        for name, i in zip(space.names, cell.index):
            values[name][i] = float(cell.params[name])
    return Grid(
        env=job.env,
        names=tuple(space.names),
        values={n: [v[i] for i in sorted(v)] for n, v in values.items()},
        cells={c.cell: tuple(c.index) for c in cells},
        space=space,
    )


# ----------------------------------------------------------------------------- groups of jobs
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


def _groups(jobs: list[JobState], env: str | None, method: str | None, include: str) -> list[Group]:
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


def _used(group: Group, include: str) -> list[JobState]:
    return [j for j in group.jobs if include == "all" or j.status == "finished"]


def _read(session: Session, cache: MetricCache, experiment_id: str, keys: Iterable[tuple[str, str]]) -> tuple[list[JobState], Snapshot]:
    snap = cache.read(session, experiment_id, keys)
    if snap is None:
        raise NotFound(experiment_id)
    return queries.job_states(session, experiment_id), snap


def _rows(view: ColumnView, snap: Snapshot, jobs: list[JobState]) -> tuple[np.ndarray, ColumnView]:
    """The column restricted to ``jobs``: (row of each value in ``jobs``, the values)."""
    lookup = np.full(max(len(snap.job_index), 1), -1, dtype=np.int64)
    for row, j in enumerate(jobs):
        code = snap.job_index.get(j.id)
        if code is not None:
            lookup[code] = row
    rows = lookup[view.job] if len(view.job) else np.empty(0, dtype=np.int64)
    keep = rows >= 0
    return rows[keep], ColumnView(view.job[keep], view.episode[keep], view.cell[keep], view.value[keep])


def _job_detail(job: JobState, episodes: np.ndarray) -> dict[str, Any]:
    return {
        "id": job.id,
        "seed": job.seed,
        "status": job.status,
        "episodes": int(episodes.size),
        "last_episode": int(episodes.max()) if episodes.size else None,
        "error": job.error,
    }


def _check_phase(phase: str) -> None:
    if phase not in PHASES:
        raise ResultError(f"phase must be one of {PHASES}, got {phase!r}")


# ----------------------------------------------------------------------------- curves
def curves(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    metric: str = "return",
    phase: str = "adapt",
    env: str | None = None,
    method: str | None = None,
    include: str = "all",
) -> dict[str, Any]:
    """Per method, on the common episode axis 0..max: n, mean, std and the 95% t band."""
    _check_phase(phase)
    jobs, snap = _read(session, cache, experiment_id, [(phase, metric)])
    groups = _groups(jobs, env, method, include)
    view = snap.columns[(phase, metric)]
    selected = [(g, _used(g, include)) for g in groups]
    parts = [(g, used, *_rows(view, snap, used)) for g, used in selected]
    last = max((int(v.episode.max()) for *_, v in parts if len(v.episode)), default=-1)
    planned = max((planned_adapt_episodes(j) for j in jobs), default=0) if phase == "adapt" else None
    width = last + 1
    methods, notes = [], []
    for group, used, rows, v in parts:
        m = seed_matrix(rows, v.episode, v.value, (len(used), width))
        b = band(m)
        with_data = sorted({int(r) for r in rows})
        details = [_job_detail(j, v.episode[rows == r]) for r, j in enumerate(used)]
        counts = group.status_counts()
        methods.append(
            {
                "env": group.env,
                "method": group.method,
                "label": group.label,
                "episodes": list(range(width)),
                "n": b.n.tolist(),
                "mean": tolist(b.mean),
                "std": tolist(b.std),
                "ci_low": tolist(b.ci_low),
                "ci_high": tolist(b.ci_high),
                "seeds": len(group.jobs),
                "seeds_used": len(used),
                "seeds_with_data": len(with_data),
                "complete_through": complete_through(b.n, len(with_data)),
                "status": counts,
                "jobs": details,
            }
        )
        notes += _notes(group, details, include)
    return {
        "experiment_id": experiment_id,
        "metric": metric,
        "phase": phase,
        "include": include,
        "episodes": list(range(width)),
        "planned_episodes": planned,
        "ci": CI_KIND,
        "seq": snap.seq,
        "methods": methods,
        "notes": notes,
    }


def _notes(group: Group, details: list[dict[str, Any]], include: str) -> list[str]:
    out = []
    longest = max((d["episodes"] for d in details), default=0)
    for d in details:
        if d["status"] == "running":
            out.append(f"{group.method}: seed {d['seed']} is running ({d['episodes']} episodes so far)")
        elif d["status"] in ("failed", "cancelled"):
            reason = f": {d['error'].splitlines()[0][:120]}" if d.get("error") else ""
            out.append(f"{group.method}: seed {d['seed']} {d['status']} after {d['episodes']} episodes{reason}")
        elif d["episodes"] < longest:
            out.append(f"{group.method}: seed {d['seed']} has {d['episodes']} of {longest} episodes")
    left_out = [j for j in group.jobs if include == "finished" and j.status != "finished"]
    if left_out:
        out.append(f"{group.method}: {len(left_out)} unfinished job(s) left out (include=finished)")
    queued = sum(j.status == "queued" for j in group.jobs)
    if queued:
        out.append(f"{group.method}: {queued} job(s) still queued")
    return out


# ----------------------------------------------------------------------------- heatmap
def _pick(grid: Grid, name: str, wanted: float | None) -> int:
    values = grid.values[name]
    if wanted is None:
        wanted = float(grid.space[name].nominal)
        return int(np.argmin([abs(v - wanted) for v in values]))
    i = int(np.argmin([abs(v - wanted) for v in values]))
    p = grid.space[name]
    if abs(values[i] - wanted) > 1e-6 * max(1.0, abs(p.high - p.low)):
        raise ResultError(f"at: {name}={wanted:g} is not on the grid; its values are {[round(v, 6) for v in values]}")
    return i


def heatmap(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    metric: str = "return",
    method: str | None = None,
    env: str | None = None,
    x: str | None = None,
    y: str | None = None,
    at: Mapping[str, float] | None = None,
    include: str = "all",
) -> dict[str, Any]:
    """Per method: the evaluation grid sliced on axes (x, y), the others held at ``at``.

    Each cell holds the mean over seeds of each seed's mean over its episodes in that
    cell, with n (seeds) and the number of episodes.  Axes not named in ``at`` are held
    at the grid value nearest their nominal value (reported in ``fixed``).
    """
    jobs, snap = _read(session, cache, experiment_id, [("eval", metric)])
    if env is None:  # one environment per heatmap: its parameters are the axes
        env = next((j.env for j in jobs if method is None or j.method == method), None)
    groups = _groups(jobs, env, method, include)
    view = snap.columns[("eval", metric)]
    at = dict(at or {})
    out_methods: list[dict[str, Any]] = []
    axes_out = fixed_out = None
    for group in groups:
        grid = grid_for(group.jobs[0])
        names = list(grid.names)
        if len(names) < 2:
            raise ResultError(f"{group.env} has a one-parameter disturbance space: no 2-D heatmap")
        for name in [x, y, *at]:
            if name is not None and name not in names:
                raise ResultError(f"unknown parameter {name!r} for {group.env}; known: {names}")
        varied = [n for n in names if len(grid.values[n]) > 1]
        order = varied + [n for n in names if n not in varied]
        gx = x or next(n for n in order if n != y)
        gy = y or next(n for n in order if n != gx)
        if gx == gy:
            raise ResultError(f"x and y must be different parameters, got {gx!r} twice")
        fixed_idx = {n: _pick(grid, n, at.get(n)) for n in names if n not in (gx, gy)}
        nx, ny = len(grid.values[gx]), len(grid.values[gy])
        ix, iy = names.index(gx), names.index(gy)
        slot = np.full(max(len(snap.cell_ids), 1), -1, dtype=np.int64)
        for code, cell_id in enumerate(snap.cell_ids):
            index = grid.cells.get(cell_id)
            if index is None or any(index[names.index(n)] != i for n, i in fixed_idx.items()):
                continue
            slot[code] = index[iy] * nx + index[ix]
        used = _used(group, include)
        rows, v = _rows(view, snap, used)
        pos = slot[v.cell] if len(v.cell) else np.empty(0, dtype=np.int64)
        keep = pos >= 0
        rows, pos, values = rows[keep], pos[keep], v.value[keep]
        per_seed = cell_means(pos, rows, values, nx * ny, len(used))
        b = band(per_seed)
        episodes = np.bincount(pos[np.isfinite(values)], minlength=nx * ny)
        out_methods.append(
            {
                "env": group.env,
                "method": group.method,
                "mean": [tolist(r) for r in b.mean.reshape(ny, nx)],
                "std": [tolist(r) for r in b.std.reshape(ny, nx)],
                "n": b.n.reshape(ny, nx).tolist(),
                "episodes": episodes.reshape(ny, nx).tolist(),
                "seeds": len(group.jobs),
                "seeds_with_data": int(len(set(rows.tolist()))),
                "status": group.status_counts(),
            }
        )
        if axes_out is None:
            axes_out = {
                "x": _axis(grid, gx),
                "y": _axis(grid, gy),
                "params": [_axis(grid, n) for n in names],
            }
            fixed_out = {n: grid.values[n][i] for n, i in fixed_idx.items()}
    finite = [c for m in out_methods for r in m["mean"] for c in r if c is not None]
    return {
        "experiment_id": experiment_id,
        "metric": metric,
        "phase": "eval",
        "env": env,
        "include": include,
        **(axes_out or {"x": None, "y": None, "params": []}),
        "fixed": fixed_out or {},
        "scale": {"min": min(finite), "max": max(finite)} if finite else {"min": None, "max": None},
        "cell": "per seed: mean over its episodes in the cell; then mean, std and n over seeds",
        "seq": snap.seq,
        "methods": out_methods,
    }


def _axis(grid: Grid, name: str) -> dict[str, Any]:
    p = grid.space[name]
    return {"name": name, "values": grid.values[name], "unit": p.unit, "nominal": float(p.nominal)}


# ----------------------------------------------------------------------------- model error
def model_error(
    session: Session, cache: MetricCache, experiment_id: str, env: str | None = None, include: str = "all"
) -> dict[str, Any]:
    """One-step MSE in the safe and the unsafe region, per method and phase, across seeds."""
    keys = [(p, m) for p in PHASES for m in MODEL_ERRORS]
    jobs, snap = _read(session, cache, experiment_id, keys)
    out = []
    for group in _groups(jobs, env, None, include):
        used = _used(group, include)
        phases: dict[str, Any] = {}
        for phase in PHASES:
            entry: dict[str, Any] = {}
            for name in MODEL_ERRORS:
                rows, v = _rows(snap.columns[(phase, name)], snap, used)
                if not len(rows):
                    continue
                width = int(v.episode.max()) + 1
                per_seed = row_means(seed_matrix(rows, v.episode, v.value, (len(used), width)), 0, width)
                entry[name] = {**spread(per_seed.tolist()).as_dict(), "episodes": int(np.isfinite(v.value).sum())}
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


# ----------------------------------------------------------------------------- summary
#: the summary's per-seed statistics, in table order
SUMMARY_METRICS = ("final_return", "violation_rate", "early_violation_rate", "eval_return", "eval_violation_rate")
#: further per-seed statistics the claims use (not in the summary table)
EXTRA_METRICS = ("early_excess_violation_rate", "mse_safe", "mse_unsafe")
_SUMMARY_KEYS = [("adapt", "return"), ("adapt", "violation_rate"), ("eval", "return"), ("eval", "violation_rate")]
_EXTRA_KEYS = [("adapt", "mse_safe"), ("adapt", "mse_unsafe")]


@dataclass
class SeedStats:
    """One (env, method): per-seed values of each statistic, aligned with ``seeds`` (NaN = none)."""

    group: Group
    used: list[JobState]
    planned: int
    early: tuple[int, int]
    final: tuple[int, int]
    values: dict[str, np.ndarray]

    @property
    def seeds(self) -> list[int]:
        return [j.seed for j in self.used]

    def seed_values(self, name: str) -> list[float | None]:
        return tolist(self.values[name])


def seed_stats(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    env: str | None = None,
    window: float = DEFAULT_WINDOW,
    include: str = "all",
    extra: bool = False,
) -> tuple[list[SeedStats], Snapshot, list[JobState]]:
    """Per (env, method) the per-seed values behind the summary (and, with ``extra``, the claims).

    Seeds are the unit: every statistic is one number per seed, and the summary's
    spreads and the comparisons' Welch tests are computed over those numbers.
    """
    if not 0.0 < window <= 1.0:
        raise ResultError(f"window must be in (0, 1], got {window}")
    jobs, snap = _read(session, cache, experiment_id, _SUMMARY_KEYS + (_EXTRA_KEYS if extra else []))
    out = []
    for group in _groups(jobs, env, None, include):
        used = _used(group, include)
        planned = max((planned_adapt_episodes(j) for j in used), default=0)

        def matrix(key: tuple[str, str]) -> np.ndarray:
            rows, v = _rows(snap.columns[key], snap, used)
            width = max(planned, int(v.episode.max()) + 1 if len(v.episode) else 0)
            return seed_matrix(rows, v.episode, v.value, (len(used), width))

        ret, vio = matrix(("adapt", "return")), matrix(("adapt", "violation_rate"))
        e_ret, e_vio = matrix(("eval", "return")), matrix(("eval", "violation_rate"))
        w = window_size(planned, window)
        final = (planned - w, planned)
        values = {
            "final_return": row_means(ret, *final),
            "violation_rate": row_means(vio, 0, vio.shape[1]),
            "early_violation_rate": row_means(vio, 0, w),
            "eval_return": row_means(e_ret, 0, e_ret.shape[1]),
            "eval_violation_rate": row_means(e_vio, 0, e_vio.shape[1]),
        }
        if extra:
            values["early_excess_violation_rate"] = values["early_violation_rate"] - values["violation_rate"]
            for _, name in _EXTRA_KEYS:
                m = matrix(("adapt", name))
                values[name] = row_means(m, 0, m.shape[1])
        out.append(SeedStats(group, used, planned, (0, w), final, values))
    return out, snap, jobs


def compare(a: SeedStats, b: SeedStats, metric: str) -> dict[str, Any]:
    """``a`` vs ``b`` on one per-seed statistic: difference a - b, 95 % interval, Welch p, n."""
    from service.results.significance import welch

    test = welch(a.seed_values(metric), b.seed_values(metric))
    return {"env": a.group.env, "metric": metric, "a": a.group.method, "b": b.group.method, **test.as_dict()}


def summary(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    env: str | None = None,
    window: float = DEFAULT_WINDOW,
    include: str = "all",
    versus: str | None = None,
) -> dict[str, Any]:
    """Method x (final return, violation rate, early violation rate, eval return / violations),
    and every pair of methods compared on each (``versus``: only the pairs with that method, as b)."""
    stats, snap, _ = seed_stats(session, cache, experiment_id, env, window, include)
    out = []
    for st in stats:
        out.append(
            {
                "env": st.group.env,
                "method": st.group.method,
                "seeds": len(st.group.jobs),
                "status": st.group.status_counts(),
                "planned_adapt_episodes": st.planned,
                "early_window": list(st.early),
                "final_window": list(st.final),
                **{name: spread(st.seed_values(name)).as_dict() for name in SUMMARY_METRICS},
            }
        )
    if versus is not None and not any(st.group.method == versus for st in stats):
        raise ResultError(f"versus: no jobs of method {versus!r}")
    comparisons = []
    for i, a in enumerate(stats):
        for b in stats[i + 1 :] if versus is None else stats:
            if a.group.env != b.group.env or a is b:
                continue
            if versus is not None and b.group.method != versus:
                continue
            comparisons += [compare(a, b, name) for name in SUMMARY_METRICS]
    return {
        "experiment_id": experiment_id,
        "window": window,
        "definitions": {
            "final_return": "per seed: mean return over the last ceil(window*E) adaptive episodes (E planned); "
            "a seed counts once it has written one of them",
            "violation_rate": "per seed: mean per-episode violation rate (unsafe steps / steps) over its adaptive episodes",
            "early_violation_rate": "per seed: mean violation rate over the first ceil(window*E) adaptive episodes",
            "eval_return": "per seed: mean return over its evaluation episodes",
            "eval_violation_rate": "per seed: mean violation rate over its evaluation episodes",
            "spread": "n, mean, std and " + CI_KIND,
            "comparisons": "a vs b on each statistic: difference mean(a) - mean(b) over per-seed values, "
            "the 95% Welch interval of the difference, Welch's t-test (t, Welch-Satterthwaite df, two-sided p), "
            "n_a and n_b seeds; null where a side has fewer than 2 seeds",
        },
        "seq": snap.seq,
        "methods": out,
        "comparisons": comparisons,
    }


def parse_at(text: str | None) -> dict[str, float]:
    """``"c_m=0.6,p_m=0.4"`` -> ``{"c_m": 0.6, "p_m": 0.4}``."""
    out: dict[str, float] = {}
    for part in (text or "").split(","):
        part = part.strip()
        if not part:
            continue
        name, sep, value = part.partition("=")
        if not sep:
            name, sep, value = part.partition(":")
        try:
            v = float(value)
        except ValueError as exc:
            raise ResultError(f"at: {part!r} is not name=value") from exc
        if not sep or not name.strip() or not math.isfinite(v):
            raise ResultError(f"at: {part!r} is not name=value")
        out[name.strip()] = v
    return out
