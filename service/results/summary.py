"""The summary: per method, one number per seed for each statistic, and every pair compared.

Definitions (also in ``docs/service.md``):

* **final return**: per seed, the mean return over the last ``ceil(window · E)``
  adaptive episodes (at least 1), ``E`` the planned number of adaptive episodes; a
  seed counts once it has written at least one episode of that window.
* **violation rate**: per seed, the mean per-episode violation rate (unsafe steps /
  steps) over all the adaptive episodes it has written.
* **early violation rate**: the same over the first ``ceil(window · E)`` adaptive
  episodes: the safety cost of adapting, which CASRL aims to keep low.
* **eval return / violation rate**: per seed, the mean over its evaluation episodes.
* **violating-episode fraction** (claims only): per seed, the fraction of its adaptive
  episodes with at least one unsafe step. It tells "violates in fewer episodes" apart
  from "violates for fewer steps", which the violation rate mixes.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from sqlalchemy.orm import Session

from service.core.queries import JobState
from service.results.aggregate import CI_KIND, row_means, spread, tolist, window_size
from service.results.cache import MetricCache, Snapshot
from service.results.jobs import (
    DEFAULT_WINDOW, Group, ResultError, episode_matrix, job_groups, planned_adapt_episodes, read_columns, schedule_key,
    used_jobs,
)
from service.results.ceiling import FEASIBLE_MIN, ORACLE_METHOD
from service.results.significance import paired, welch


#: the summary's per-seed statistics, in table order
SUMMARY_METRICS = ("final_return", "violation_rate", "early_violation_rate", "eval_return", "eval_violation_rate")
#: per-seed statistics read against the oracle's ceiling (service.results.ceiling): only where an
#: experiment holds oracle jobs, over the feasible episodes of each seed
CEILING_SUMMARY_METRICS = ("normalized_return", "normalized_final_return", "feasible_eval_return")
#: further per-seed statistics the claims use (not in the summary table)
EXTRA_METRICS = ("early_excess_violation_rate", "violating_episode_fraction", "mse_safe", "mse_unsafe")
#: the phase whose episodes each statistic is computed from (which schedule must match for seeds to pair)
METRIC_PHASE = {name: "eval" if name.startswith("eval_") else "adapt" for name in SUMMARY_METRICS + EXTRA_METRICS}
METRIC_PHASE.update({"normalized_return": "eval", "normalized_final_return": "adapt", "feasible_eval_return": "eval"})
_SUMMARY_KEYS = [("adapt", "return"), ("adapt", "violation_rate"), ("eval", "return"), ("eval", "violation_rate"),
                 ("adapt", "normalized_return"), ("eval", "normalized_return"), ("eval", "feasible_return")]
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
    #: phase -> episodes paired with a feasible / infeasible ceiling, and unpaired (service.results.ceiling)
    ceiling: dict[str, dict[str, int]] = field(default_factory=dict)
    _schedules: dict[str, set[str]] = field(default_factory=dict, repr=False)  # phase -> schedule keys, computed once

    @property
    def seeds(self) -> list[int]:
        return [j.seed for j in self.used]

    def seed_values(self, name: str) -> list[float | None]:
        return tolist(self.values[name])

    def schedules(self, phase: str) -> set[str]:
        if phase not in self._schedules:
            self._schedules[phase] = {schedule_key(j, phase) for j in self.used}
        return self._schedules[phase]

    def paired_seeds(self, other: SeedStats, phase: str) -> set[int] | None:
        """The seeds a paired test of a ``phase`` statistic uses, or None where the two schedules differ.

        Only seeds whose jobs finished on both sides: a running or stopped job's value covers
        only the episodes it wrote, which are not the other side's.
        """
        if not self.used or not other.used or len(self.schedules(phase) | other.schedules(phase)) != 1:
            return None
        return {j.seed for j in self.used if j.status == "finished"} & {j.seed for j in other.used if j.status == "finished"}

    def by_seed(self, name: str, seeds: set[int] | None = None) -> dict[int, float | None]:
        """Seed -> value, only ``seeds`` when given."""
        return {s: v for s, v in zip(self.seeds, self.seed_values(name)) if seeds is None or s in seeds}


def seed_stats(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    env: str | None = None,
    window: float = DEFAULT_WINDOW,
    include: str = "all",
    extra: bool = False,
    feasible_min: float = FEASIBLE_MIN,
) -> tuple[list[SeedStats], Snapshot, list[JobState]]:
    """Per (env, method) the per-seed values behind the summary (and, with ``extra``, the claims).

    Seeds are the unit: every statistic is one number per seed, and the summary's
    spreads and the comparisons' Welch tests are computed over those numbers.
    """
    if not 0.0 < window <= 1.0:
        raise ResultError(f"window must be in (0, 1], got {window}")
    jobs, snap = read_columns(session, cache, experiment_id, _SUMMARY_KEYS + (_EXTRA_KEYS if extra else []), feasible_min)
    out = []
    for group in job_groups(jobs, env, None, include):
        used = used_jobs(group, include)
        planned = max((planned_adapt_episodes(j) for j in used), default=0)

        def matrix(key: tuple[str, str]) -> np.ndarray:
            return episode_matrix(snap.columns[key], snap, used, planned)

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
        n_ret, n_eval, f_eval = (matrix(k) for k in [("adapt", "normalized_return"), ("eval", "normalized_return"),
                                                     ("eval", "feasible_return")])
        values["normalized_return"] = row_means(n_eval, 0, n_eval.shape[1])
        values["normalized_final_return"] = row_means(n_ret, *final)
        values["feasible_eval_return"] = row_means(f_eval, 0, f_eval.shape[1])
        codes = [snap.job_index[j.id] for j in used if j.id in snap.job_index]
        ceiling = {phase: snap.ceiling[phase].of(codes) for phase in ("adapt", "eval")}
        if extra:
            values["early_excess_violation_rate"] = values["early_violation_rate"] - values["violation_rate"]
            violated = np.where(np.isfinite(vio), (vio > 0).astype(float), np.nan)  # NaN > 0 is False, silently
            values["violating_episode_fraction"] = row_means(violated, 0, violated.shape[1])
            for _, name in _EXTRA_KEYS:
                m = matrix(("adapt", name))
                values[name] = row_means(m, 0, m.shape[1])
        out.append(SeedStats(group, used, planned, (0, w), final, values, ceiling))
    return out, snap, jobs


def compare(a: SeedStats, b: SeedStats, metric: str, seeds: set[int] | None) -> dict[str, Any]:
    """``a`` vs ``b`` on one per-seed statistic: difference a - b, 95 % interval, Welch p, n; and the
    paired test over ``seeds`` (:meth:`SeedStats.paired_seeds`; null where the schedules differ)."""
    test = welch(a.seed_values(metric), b.seed_values(metric))
    pair = paired(a.by_seed(metric, seeds), b.by_seed(metric, seeds)).as_dict() if seeds is not None else None
    return {"env": a.group.env, "metric": metric, "a": a.group.method, "b": b.group.method, **test.as_dict(), "paired": pair}


def pairing(a: SeedStats, b: SeedStats) -> dict[str, set[int] | None]:
    """Per phase, the seeds of ``a`` and ``b`` that pair up (None where their schedules differ)."""
    return {phase: a.paired_seeds(b, phase) for phase in ("adapt", "eval")}


def summary(
    session: Session,
    cache: MetricCache,
    experiment_id: str,
    env: str | None = None,
    window: float = DEFAULT_WINDOW,
    include: str = "all",
    versus: str | None = None,
    feasible_min: float = FEASIBLE_MIN,
) -> dict[str, Any]:
    """Method x (final return, violation rate, early violation rate, eval return / violations),
    and every pair of methods compared on each (``versus``: only the pairs with that method, as b).

    Where the experiment holds oracle jobs, also each method's returns read against the
    ceiling (``normalized_return`` and the others of :data:`CEILING_SUMMARY_METRICS`), with
    the episodes left out as infeasible counted apart, and those compared too."""
    stats, snap, jobs = seed_stats(session, cache, experiment_id, env, window, include, feasible_min=feasible_min)
    has_oracle = any(j.method == ORACLE_METHOD for j in jobs)
    metrics = SUMMARY_METRICS + (CEILING_SUMMARY_METRICS if has_oracle else ())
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
                **{name: spread(st.seed_values(name)).as_dict() for name in metrics},
                **({"ceiling": st.ceiling} if has_oracle else {}),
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
            seeds = pairing(a, b)
            comparisons += [compare(a, b, name, seeds[METRIC_PHASE[name]]) for name in metrics]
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
            **({
                "normalized_return": "per seed: mean over its feasible evaluation episodes of return / oracle_return, "
                "the oracle's return on the same episode (same env, seed and schedule); an episode is feasible when "
                f"oracle_return >= {feasible_min:g}",
                "normalized_final_return": "per seed: the same over the feasible episodes of the final adaptive window",
                "feasible_eval_return": "per seed: mean raw return over its feasible evaluation episodes",
                "ceiling": "per phase: episodes paired with a feasible ceiling, with an infeasible one (left out of "
                "the normalized statistics), and with no oracle episode to pair with",
            } if has_oracle else {}),
            "comparisons": "a vs b on each statistic: difference mean(a) - mean(b) over per-seed values, "
            "the 95% Welch interval of the difference, Welch's t-test (t, Welch-Satterthwaite df, two-sided p), "
            "n_a and n_b seeds; null where a side has fewer than 2 seeds. "
            "paired: where a and b ran the same schedule of the statistic's phase (a seed then draws the same "
            "disturbances and start states for both), the paired t-test of the per-seed differences a - b over the "
            "seeds whose jobs finished on both sides (n, mean difference, 95% interval, t, df = n - 1, p); "
            "null where the schedules differ",
        },
        "feasible_min": feasible_min if has_oracle else None,
        "seq": snap.seq,
        "methods": out,
        "comparisons": comparisons,
    }
