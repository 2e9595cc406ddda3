"""Heatmaps: the evaluation grid sliced on two parameters, the others held fixed."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.results.aggregate import band, cell_means, tolist
from service.results.cache import MetricCache
from service.results.ceiling import CEILING_METRICS, FEASIBLE_MIN
from service.results.grid import Grid, grid_for
from service.results.jobs import ResultError, job_groups, read_columns, column_rows, used_jobs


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
    feasible_min: float = FEASIBLE_MIN,
) -> dict[str, Any]:
    """Per method: the evaluation grid sliced on axes (x, y), the others held at ``at``.

    Each cell holds the mean over seeds of each seed's mean over its episodes in that
    cell, with n (seeds) and the number of episodes.  Axes not named in ``at`` are held
    at the grid value nearest their nominal value (reported in ``fixed``).
    """
    jobs, snap = read_columns(session, cache, experiment_id, [("eval", metric)], feasible_min)
    counts = snap.ceiling.get("eval") if metric in CEILING_METRICS else None
    if env is None:  # one environment per heatmap: its parameters are the axes
        env = next((j.env for j in jobs if method is None or j.method == method), None)
    groups = job_groups(jobs, env, method, include)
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
        used = used_jobs(group, include)
        rows, v = column_rows(view, snap, used)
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
                **({"ceiling": counts.of([snap.job_index[j.id] for j in used if j.id in snap.job_index])}
                   if counts is not None else {}),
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
        **({"feasible_min": feasible_min} if counts is not None else {}),
        "seq": snap.seq,
        "methods": out_methods,
    }


def _axis(grid: Grid, name: str) -> dict[str, Any]:
    p = grid.space[name]
    return {"name": name, "values": grid.values[name], "unit": p.unit, "nominal": float(p.nominal)}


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
