"""Bounds on size-like settings, derived from the memory a job may use.

A spec such as ``cem.population: 10**12`` is valid for the library's config tree, and
the worker would then try to allocate terabytes.  Rather than a list of limits picked by
taste, the service estimates the bytes a job's largest structures take from the
resolved configuration, and refuses a spec whose estimate exceeds the memory budget
of one job (``CASRL_JOB_MEMORY_BYTES``; by default the physical memory of the machine
that validates the spec).  The error names the setting that pushed it over.

The estimate is a lower bound of the real peak (fp32, no allocator overhead), so a spec
it refuses could never run; it counts:

* the planner's rollout rows (population x particles) through the widest network
  layers, the attention over the episode context, and the trajectories over the horizon;
* the CEM samples (population x horizon x action dimension, per iteration);
* the ensemble's weights with their gradients and Adam moments (members x layers);
* the replay of every step of the run (episodes x steps x transition width).
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

F32 = 4


def physical_memory() -> int:
    """Bytes of RAM on this machine (8 GiB when the OS does not say)."""
    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 8 << 30


def job_memory_budget() -> int:
    raw = os.environ.get("CASRL_JOB_MEMORY_BYTES")
    if raw:
        try:
            return max(1 << 20, int(float(raw)))
        except ValueError:
            pass
    return physical_memory()


@dataclass(frozen=True)
class Estimate:
    total: int
    parts: dict[str, int]


#: the size-like settings a spec may override, with the config path each is read from
SIZE_SETTINGS = (
    "cem.population",
    "cem.iterations",
    "planner.particles",
    "planner.horizon",
    "planner.context_size",
    "ensemble.members",
    "adapt_episodes",
    "env.episode_steps",
)


def _get(cfg: Any, path: str, default: int = 1) -> int:
    node = cfg
    for part in path.split("."):
        node = getattr(node, part, None)
        if node is None:
            return default
    try:
        return int(node)
    except (TypeError, ValueError):
        return default


def _widths(hidden: Any) -> list[int]:
    try:
        return [int(h) for h in hidden] or [1]
    except TypeError:
        return [1]


def estimate(cfg: Any, obs_dim: int, act_dim: int, episodes: int) -> Estimate:
    """Bytes the job's largest structures need (see the module docstring)."""
    pop = _get(cfg, "cem.population")
    iters = _get(cfg, "cem.iterations")
    particles = _get(cfg, "planner.particles")
    horizon = _get(cfg, "planner.horizon")
    context = _get(cfg, "planner.context_size", 0)
    members = _get(cfg, "ensemble.members")
    steps = _get(cfg, "env.episode_steps", 200) or 200
    ens = _widths(getattr(getattr(cfg, "ensemble", None), "hidden", [1]))
    anp = _widths(getattr(getattr(cfg, "anp", None), "hidden", [1]))
    heads = _get(cfg, "anp.heads")
    rows = pop * particles
    width = max(ens + anp)
    dim = obs_dim + act_dim
    layers = [dim, *ens, 2 * obs_dim]
    weights = sum(a * b + b for a, b in zip(layers, layers[1:]))
    parts = {
        "planner activations": rows * width * F32 * 2,
        "context attention": rows * context * heads * F32,
        "trajectories": rows * horizon * (obs_dim + 2) * F32,
        "cem samples": pop * horizon * act_dim * F32 * 2 * max(1, min(iters, 2)),
        "ensemble training": members * weights * F32 * 4,
        "replay": episodes * steps * (2 * obs_dim + act_dim + 1) * F32,
    }
    return Estimate(sum(parts.values()), parts)


def _fmt(n: int) -> str:
    for unit, size in (("TiB", 1 << 40), ("GiB", 1 << 30), ("MiB", 1 << 20)):
        if n >= size:
            return f"{n / size:.1f} {unit}"
    return f"{n} B"


def check(cfg: Any, reference: Any, obs_dim: int, act_dim: int, episodes: int, budget: int | None = None) -> str | None:
    """None when the job fits in ``budget``; else a message naming the setting to blame.

    ``reference``: the same job at its preset (no overrides); the setting blamed is the
    one that grew most against it.
    """
    budget = budget or job_memory_budget()
    est = estimate(cfg, obs_dim, act_dim, episodes)
    if est.total <= budget:
        return None
    ratios = {p: _get(cfg, p) / max(1, _get(reference, p)) for p in SIZE_SETTINGS}
    worst = max(ratios, key=lambda p: ratios[p])
    biggest = max(est.parts, key=lambda k: est.parts[k])
    return (
        f"{worst}={_get(cfg, worst)}: this job needs at least {_fmt(est.total)} ({biggest}: {_fmt(est.parts[biggest])}), "
        f"over the {_fmt(budget)} one job may use (CASRL_JOB_MEMORY_BYTES)"
    )
