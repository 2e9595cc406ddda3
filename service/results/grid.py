"""An evaluation grid, rebuilt by the library from the configuration on the job row."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from service.core.queries import JobState
from service.results.jobs import ResultError, job_config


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
