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

A second bound is on time, not memory: the planner's work per horizon step.  A cancel
(or a preemption) is noticed by the planner between horizon steps (``casrl.planning.mpc``),
so one horizon step is the longest stretch a stop may have to wait for; a spec whose
step would take seconds is refused, so a cancel lands within a second or two at any
accepted size.  ``cem.population: 1000000`` on the smoke cart-pole was accepted before
(it fits in memory) and one control step took minutes: one horizon step there is about
4 million rows through h and g, several seconds on a core.  The work is estimated as
rows (population x particles) x (the multiply-adds of h's and g's layers and g's
attention per row, plus a per-row cost of the elementwise operations), and the default
budget (``CASRL_PLANNER_STEP_WORK``, multiply-add equivalents) is what one shared CPU
core did in about half a second when measured (smoke and paper cart-pole planners, one
thread, the host busy).  It admits the paper's planner (500 x 20) on both environments
with room to spare; a deployment whose workers plan on a GPU may raise it.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

F32 = 4


#: multiply-add equivalents one horizon step of the planner may take (``CASRL_PLANNER_STEP_WORK``): about
#: half a second on one busy CPU core, measured at 2-9 multiply-add equivalents per ns with the row cost below
PLANNER_STEP_WORK = 1_000_000_000
#: a planner row's elementwise work per horizon step (activations, normalisation, noise, state update),
#: in multiply-add equivalents: the per-row time not explained by the layers' multiply-adds when measured
ROW_OVERHEAD = 10_000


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


def planner_step_budget() -> int:
    raw = os.environ.get("CASRL_PLANNER_STEP_WORK")
    if raw:
        try:
            return max(1, int(float(raw)))
        except ValueError:
            pass
    return PLANNER_STEP_WORK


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


def _macs(layers: list[int]) -> int:
    return sum(a * b for a, b in zip(layers, layers[1:]))


def planner_step_work(cfg: Any, obs_dim: int, act_dim: int) -> int:
    """Multiply-add equivalents of one horizon step over every planner row (see the module docstring).

    Counts h and g for every method (PETS runs h alone, so this over-counts it: a bound,
    not a forecast); g attends over at most one episode of context.
    """
    rows = _get(cfg, "cem.population") * _get(cfg, "planner.particles")
    steps = _get(cfg, "env.episode_steps", 200) or 200
    context = min(_get(cfg, "planner.context_size", 0), steps)
    det, latent = _get(cfg, "anp.det_dim", 8), _get(cfg, "anp.latent_dim", 8)
    dim = obs_dim + act_dim
    h = _macs([dim, *_widths(getattr(getattr(cfg, "ensemble", None), "hidden", [1])), 2 * obs_dim])
    g = _macs([det + latent + dim, *_widths(getattr(getattr(cfg, "anp", None), "hidden", [1])), 2 * obs_dim])
    attention = dim * det + 2 * context * det
    return rows * (h + g + attention + ROW_OVERHEAD)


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
    ratios = {p: _get(cfg, p) / max(1, _get(reference, p)) for p in SIZE_SETTINGS}
    if est.total > budget:
        worst = max(ratios, key=lambda p: ratios[p])
        biggest = max(est.parts, key=lambda k: est.parts[k])
        return (
            f"{worst}={_get(cfg, worst)}: this job needs at least {_fmt(est.total)} ({biggest}: {_fmt(est.parts[biggest])}), "
            f"over the {_fmt(budget)} one job may use (CASRL_JOB_MEMORY_BYTES)"
        )
    work, allowed = planner_step_work(cfg, obs_dim, act_dim), planner_step_budget()
    if work > allowed:
        step_settings = ("cem.population", "planner.particles", "planner.context_size")
        worst = max(step_settings, key=lambda p: ratios[p])
        return (
            f"{worst}={_get(cfg, worst)}: one horizon step of the planner would take about {work:.2g} multiply-adds, "
            f"over the {allowed:.2g} that keep a cancel within a second or two (CASRL_PLANNER_STEP_WORK)"
        )
    return None
