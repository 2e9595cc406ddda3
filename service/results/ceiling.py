"""Every return read against its ceiling: the oracle's return on the same episode.

An experiment that holds ``oracle`` jobs (the planner on the true dynamics, see
``casrl.methods.oracle``) knows, for every episode of every seed, how much of that
episode the planner can do at all.  A seed fixes every episode's disturbance draw and
start state (``casrl.run.build_schedule``), so a job and the oracle job of the same
environment, seed and schedule (:func:`~service.results.jobs.schedule_key`) meet the
same episode at the same ``(phase, episode, cell)`` key.  For each such episode:

* ``oracle_return``: the oracle's return there;
* ``regret = oracle_return - return``;
* ``normalized_return = return / oracle_return``;
* ``feasible_return``: the raw return, on the feasible episodes only (to read beside the ratio).

An episode whose oracle return is below ``feasible_min`` (100 by default, out of 200 on
the cart-pole) is **infeasible**: even perfect predictions do not get the task done, so a
ratio there measures noise.  ``regret`` and ``normalized_return`` leave such episodes
out, and every answer counts them apart (:class:`CeilingCounts`) instead of mixing them
into a mean.  ``oracle_return`` itself is kept for every paired episode.

These metrics are derived, never stored: they are computed from the ``return`` column of
the metric cache on each read, so they follow a running study as its rows arrive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from service.core.queries import JobState
from service.results.cache import ColumnView, row_keys

ORACLE_METHOD = "oracle"
#: the metrics this module derives from ``return``
CEILING_METRICS = ("oracle_return", "regret", "normalized_return", "feasible_return")
#: the least oracle return of a feasible episode (the cart-pole's return is at most 200)
FEASIBLE_MIN = 100.0


@dataclass
class CeilingCounts:
    """Per job code, per phase: episodes paired with a feasible ceiling, with an infeasible one, unpaired."""

    feasible: dict[int, int] = field(default_factory=dict)
    infeasible: dict[int, int] = field(default_factory=dict)
    unpaired: dict[int, int] = field(default_factory=dict)

    def of(self, codes: list[int]) -> dict[str, int]:
        return {
            "feasible": sum(self.feasible.get(c, 0) for c in codes),
            "infeasible": sum(self.infeasible.get(c, 0) for c in codes),
            "unpaired": sum(self.unpaired.get(c, 0) for c in codes),
        }


def partners(jobs: list[JobState], job_index: dict[str, int], phase: str) -> dict[int, int]:
    """Job code -> the code of the oracle job of the same env, seed and ``phase`` schedule.

    Where several oracle jobs qualify (a resubmission), a finished one is preferred.
    """
    from service.results.jobs import schedule_key

    jobs = [j for j in jobs if j.id in job_index]
    if not any(j.method == ORACLE_METHOD for j in jobs):
        return {}
    key = {j.id: (j.env, j.seed, schedule_key(j, phase)) for j in jobs}  # each job's config read once
    oracles: dict[tuple[str, int, str], JobState] = {}
    for j in jobs:
        if j.method == ORACLE_METHOD and (
            key[j.id] not in oracles or (j.status == "finished" and oracles[key[j.id]].status != "finished")
        ):
            oracles[key[j.id]] = j
    return {job_index[j.id]: job_index[oracles[key[j.id]].id] for j in jobs if key[j.id] in oracles}


def derive(
    returns: ColumnView, jobs: list[JobState], job_index: dict[str, int], phase: str, feasible_min: float = FEASIBLE_MIN
) -> tuple[dict[str, ColumnView], CeilingCounts]:
    """The ceiling columns of one phase (:data:`CEILING_METRICS`) from its ``return`` column, and the counts."""
    pair = partners(jobs, job_index, phase)
    n = len(returns.value)
    hit = np.zeros(n, dtype=bool)
    ceiling = np.full(n, np.nan)
    if pair and n:
        codes = np.full(int(max(returns.job.max(), max(pair)) + 1), -1, dtype=np.int64)
        codes[list(pair)] = list(pair.values())
        oracle_code = codes[returns.job]
        of_oracle = np.isin(returns.job, np.array(sorted(set(pair.values())), dtype=np.int64))
        okeys = row_keys(returns.job, returns.episode, returns.cell)[of_oracle]
        order = np.argsort(okeys, kind="stable")
        okeys, ovals = okeys[order], returns.value[of_oracle][order]
        if len(okeys):
            # each row's own (episode, cell) looked up in its oracle job's rows
            want = row_keys(np.maximum(oracle_code, 0), returns.episode, returns.cell)
            pos = np.minimum(np.searchsorted(okeys, want), len(okeys) - 1)
            hit = (oracle_code >= 0) & (okeys[pos] == want)
            ceiling = np.where(hit, ovals[pos], np.nan)
    feasible = hit & np.isfinite(ceiling) & (ceiling >= feasible_min)
    counts = CeilingCounts()
    for name, mask in (("feasible", feasible), ("infeasible", hit & ~feasible), ("unpaired", ~hit)):
        per_job = np.bincount(returns.job[mask], minlength=int(returns.job.max()) + 1 if n else 0)
        getattr(counts, name).update({int(c): int(per_job[c]) for c in np.unique(returns.job)})

    def view(mask: np.ndarray, values: np.ndarray) -> ColumnView:
        return ColumnView(returns.job[mask], returns.episode[mask], returns.cell[mask], values[mask])

    with np.errstate(invalid="ignore", divide="ignore"):
        out = {
            "oracle_return": view(hit, ceiling),
            "regret": view(feasible, ceiling - returns.value),
            "normalized_return": view(feasible, returns.value / ceiling),
            "feasible_return": view(feasible, returns.value),
        }
    return out, counts
