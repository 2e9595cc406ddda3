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
from service.results.cache import ColumnView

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
    #: job code -> the oracle job's code it is read against
    partner: dict[int, int] = field(default_factory=dict)

    def of(self, codes: list[int]) -> dict[str, int]:
        return {
            "feasible": sum(self.feasible.get(c, 0) for c in codes),
            "infeasible": sum(self.infeasible.get(c, 0) for c in codes),
            "unpaired": sum(self.unpaired.get(c, 0) for c in codes),
        }


def _keys(view: ColumnView, job: np.ndarray) -> np.ndarray:
    return (job.astype(np.int64) << 44) | (view.episode.astype(np.int64) << 20) | view.cell.astype(np.int64)


def partners(jobs: list[JobState], job_index: dict[str, int], phase: str) -> dict[int, int]:
    """Job code -> the code of the oracle job of the same env, seed and ``phase`` schedule.

    Where several oracle jobs qualify (a resubmission), a finished one is preferred.
    """
    from service.results.jobs import schedule_key

    oracles: dict[tuple[str, int, str], JobState] = {}
    for j in jobs:
        if j.method != ORACLE_METHOD or j.id not in job_index:
            continue
        key = (j.env, j.seed, schedule_key(j, phase))
        if key not in oracles or (j.status == "finished" and oracles[key].status != "finished"):
            oracles[key] = j
    out: dict[int, int] = {}
    if not oracles:
        return out
    for j in jobs:
        o = oracles.get((j.env, j.seed, schedule_key(j, phase)))
        if o is not None and j.id in job_index:
            out[job_index[j.id]] = job_index[o.id]
    return out


def derive(
    returns: ColumnView, jobs: list[JobState], job_index: dict[str, int], phase: str, feasible_min: float = FEASIBLE_MIN
) -> tuple[dict[str, ColumnView], CeilingCounts]:
    """The three ceiling columns of one phase from its ``return`` column, and the episode counts."""
    counts = CeilingCounts()
    pair = partners(jobs, job_index, phase)
    counts.partner = pair
    empty = ColumnView(*(np.empty(0, dtype=a.dtype) for a in (returns.job, returns.episode, returns.cell, returns.value)))
    if not pair or not len(returns.value):
        for code in {int(c) for c in returns.job.tolist()}:
            counts.unpaired[code] = int((returns.job == code).sum())
        return {name: empty for name in CEILING_METRICS}, counts
    codes = np.full(int(max(returns.job.max(), max(pair)) + 1), -1, dtype=np.int64)
    for job, oracle in pair.items():
        codes[job] = oracle
    oracle_code = codes[returns.job]
    is_oracle_row = np.isin(returns.job, np.array(sorted(set(pair.values())), dtype=np.int64))
    okeys = _keys(returns, returns.job)[is_oracle_row]
    ovals = returns.value[is_oracle_row]
    order = np.argsort(okeys, kind="stable")
    okeys, ovals = okeys[order], ovals[order]
    want = _keys(returns, np.maximum(oracle_code, 0))
    pos = np.searchsorted(okeys, want)
    pos_ok = pos < len(okeys)
    hit = (oracle_code >= 0) & pos_ok & (okeys[np.minimum(pos, max(len(okeys) - 1, 0))] == want if len(okeys) else False)
    ceiling = np.where(hit, ovals[np.minimum(pos, max(len(ovals) - 1, 0))] if len(ovals) else np.nan, np.nan)
    feasible = hit & np.isfinite(ceiling) & (ceiling >= feasible_min)
    infeasible = hit & ~feasible
    for code in {int(c) for c in returns.job.tolist()}:
        mine = returns.job == code
        counts.feasible[code] = int((mine & feasible).sum())
        counts.infeasible[code] = int((mine & infeasible).sum())
        counts.unpaired[code] = int((mine & ~hit).sum())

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
