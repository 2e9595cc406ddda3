"""Aggregation maths against values worked out by hand, on the real store (SQLite and PostgreSQL).

The known set (``build_known``): cart-pole, 4 planned adaptive episodes, a 2x2x2
evaluation grid, methods casrl and pets, 3 seeds each:

    casrl seed 0  finished   adapt return 1 2 3 4      eval return 1..8 (one per cell)
    casrl seed 1  finished   adapt return 3 4 . 6      eval: only cells 0-0-1 (10) and 1-1-1 (20)
    casrl seed 2  running    adapt return 5 6          (no eval yet)
    pets  seed 0  failed     adapt return 10           (then an error)
    pets  seeds 1, 2 queued
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from service.results.aggregate import band, cell_means, complete_through, row_means, spread, t_critical, window_size
from service.results.cache import MetricCache
from service.results.curves import curves
from service.results.heatmap import heatmap
from service.results.jobs import ResultError
from service.results.model_error import model_error
from service.results.summary import summary
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.core import jobs as t
from service.core.db import Database
from service.core.records import write_records

T2, T1 = 4.302652729749464, 12.706204736174707  # t(0.975, df) from printed tables

KNOWN_SPEC = {
    "name": "known",
    "env": "cartpole",
    "methods": ["casrl", "pets"],
    "seeds": 3,
    "episodes": 4,
    "grid": {"size": 2},
    "overrides": {"env.episode_steps": 10},
}
ADAPT_RETURN = {0: [1, 2, 3, 4], 1: [3, 4, None, 6], 2: [5, 6]}  # None: the episode is missing
ADAPT_VIOL = {0: [0.1, 0.2, 0.3, 0.4], 1: [0.0, 0.2, None, 0.4], 2: [0.5, 0.3]}
MSE_SAFE = {0: [0.1, 0.2, float("nan"), 0.3], 1: [0.4, float("nan"), None, float("nan")], 2: [float("nan"), float("nan")]}
EVAL_RETURN = {0: {i: float(i + 1) for i in range(8)}, 1: {1: 10.0, 7: 20.0}}
CELLS = ["0-0-0", "0-0-1", "0-1-0", "0-1-1", "1-0-0", "1-0-1", "1-1-0", "1-1-1"]  # (l, p_m, c_m), c_m fastest


def _adapt(seed: int) -> list[dict[str, Any]]:
    out = []
    for e, ret in enumerate(ADAPT_RETURN[seed]):
        if ret is None:
            continue
        out.append({"phase": "adapt", "episode": e, "cell": None, "params": {"l": 0.5},
                    "metrics": {"return": ret, "violation_rate": ADAPT_VIOL[seed][e], "mse_safe": MSE_SAFE[seed][e],
                                "mse_unsafe": float("nan")}})
    return out


def _eval(seed: int) -> list[dict[str, Any]]:
    return [{"phase": "eval", "episode": e, "cell": CELLS[e], "params": {}, "metrics": {"return": v, "violation_rate": 0.0}}
            for e, v in EVAL_RETURN.get(seed, {}).items()]


def build_known(database: Database, settings: Settings) -> tuple[str, dict[tuple[str, int], str]]:
    """The known set in the store, through the store's own write paths; returns (experiment id, job ids)."""
    spec = ExperimentSpec.model_validate(KNOWN_SPEC)
    with database.write() as s:
        created = create_experiment(s, spec, settings)
    exp_id = created.experiment.id
    ids = {(j.method, j.seed): j.id for j in _jobs(database, exp_id)}
    with database.write() as s:
        for seed in (0, 1, 2):
            t.claim(s, ids[("casrl", seed)], 1, "w")
            write_records(s, exp_id, ids[("casrl", seed)], _adapt(seed))
            write_records(s, exp_id, ids[("casrl", seed)], _eval(seed))
        for seed in (0, 1):
            t.finish(s, ids[("casrl", seed)], 1, {})
        t.claim(s, ids[("pets", 0)], 1, "w")
        write_records(s, exp_id, ids[("pets", 0)], [
            {"phase": "adapt", "episode": 0, "cell": None, "params": {}, "metrics": {"return": 10.0, "violation_rate": 0.5}}])
        t.fail(s, ids[("pets", 0)], 1, "FloatingPointError: non-finite loss", "Traceback ...")
    return exp_id, ids


def _jobs(database: Database, exp_id: str) -> list[Any]:
    from service.core import queries

    with database.read() as s:
        return queries.job_states(s, exp_id)


@pytest.fixture
def known(database: Database, settings: Settings) -> tuple[Database, str, dict[tuple[str, int], str]]:
    exp_id, ids = build_known(database, settings)
    return database, exp_id, ids


def run(database: Database, fn: Any, exp_id: str, cache: MetricCache | None = None, **kw: Any) -> dict[str, Any]:
    with database.read() as s:
        return fn(s, cache or MetricCache(), exp_id, **kw)


def by_method(payload: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {m["method"]: m for m in payload["methods"]}


# ----------------------------------------------------------------------------- pure maths
def test_t_critical_matches_printed_tables_and_scipy() -> None:
    from scipy import stats

    assert t_critical(1) == pytest.approx(T1, abs=1e-9)
    assert t_critical(2) == pytest.approx(T2, abs=1e-9)
    assert t_critical(4) == pytest.approx(2.776445105, abs=1e-8)
    assert t_critical(9) == pytest.approx(2.262157163, abs=1e-8)
    for df in (3, 5, 7, 10, 20, 29, 30, 57, 120, 1000):
        assert t_critical(df) == pytest.approx(stats.t.ppf(0.975, df), abs=1e-9)
        assert t_critical(df, 0.9) == pytest.approx(stats.t.ppf(0.95, df), abs=1e-9)


def test_spread_by_hand() -> None:
    s = spread([1.0, 2.0, 3.0, 4.0, None, float("nan")])  # None and NaN are left out
    std = math.sqrt(5 / 3)
    half = 3.182446305284263 * std / 2
    assert (s.n, s.mean) == (4, 2.5)
    assert s.std == pytest.approx(std) and s.ci_low == pytest.approx(2.5 - half) and s.ci_high == pytest.approx(2.5 + half)
    assert spread([7.0]).as_dict() == {"n": 1, "mean": 7.0, "std": None, "ci_low": None, "ci_high": None}
    assert spread([]).n == 0 and spread([]).mean is None


def test_band_with_missing_values_by_hand() -> None:
    m = np.array([[1.0, 2.0, 3.0], [3.0, 4.0, np.nan], [5.0, np.nan, np.nan]])
    b = band(m)
    assert b.n.tolist() == [3, 2, 1]
    assert b.mean.tolist() == [3.0, 3.0, 3.0]
    assert b.std[:2] == pytest.approx([2.0, math.sqrt(2)]) and math.isnan(b.std[2])
    assert b.ci_high[0] - 3.0 == pytest.approx(T2 * 2 / math.sqrt(3))
    assert b.ci_high[1] - 3.0 == pytest.approx(T1 * math.sqrt(2) / math.sqrt(2))
    assert math.isnan(b.ci_low[2])  # one seed: no interval
    assert complete_through(b.n, 3) == 0 and complete_through(b.n, 1) == 2 and complete_through(np.array([0, 3]), 3) == -1


def test_windows_and_cell_means_by_hand() -> None:
    assert [window_size(e, 0.1) for e in (0, 1, 4, 10, 11, 100)] == [0, 1, 1, 1, 2, 10]
    m = np.array([[1.0, 2.0, np.nan, 4.0], [np.nan, np.nan, np.nan, np.nan]])
    assert row_means(m, 0, 2).tolist()[0] == 1.5 and math.isnan(row_means(m, 0, 4)[1])
    assert row_means(m, 2, 4).tolist()[0] == 4.0
    # two episodes per cell for seed 0, one for seed 1: each seed's cell mean first
    cells = cell_means(np.array([0, 0, 1, 0]), np.array([0, 0, 0, 1]), np.array([1.0, 3.0, 5.0, 10.0]), 2, 2)
    assert cells[0].tolist() == [2.0, 5.0] and cells[1, 0] == 10.0 and math.isnan(cells[1, 1])


# ----------------------------------------------------------------------------- the known set, through the store
def test_curves_on_the_known_set(known: tuple[Database, str, dict]) -> None:
    database, exp_id, _ = known
    c = run(database, curves, exp_id)
    assert c["episodes"] == [0, 1, 2, 3] and c["planned_episodes"] == 4
    casrl, pets = by_method(c)["casrl"], by_method(c)["pets"]
    assert casrl["n"] == [3, 3, 1, 2]
    assert casrl["mean"] == [3.0, 4.0, 3.0, 5.0]
    assert casrl["std"][:2] == pytest.approx([2.0, 2.0]) and casrl["std"][2] is None
    assert casrl["std"][3] == pytest.approx(math.sqrt(2))
    assert casrl["ci_high"][0] == pytest.approx(3.0 + T2 * 2 / math.sqrt(3))
    assert casrl["ci_low"][3] == pytest.approx(5.0 - T1) and casrl["ci_low"][2] is None
    assert casrl["complete_through"] == 1 and casrl["seeds_with_data"] == 3
    assert casrl["status"]["running"] == 1 and casrl["status"]["finished"] == 2
    running = [j for j in casrl["jobs"] if j["status"] == "running"]
    assert running[0]["episodes"] == 2 and running[0]["last_episode"] == 1
    assert pets["n"] == [1, 0, 0, 0] and pets["mean"] == [10.0, None, None, None]
    assert any("failed after 1 episodes: FloatingPointError" in n for n in c["notes"])
    assert any("pets: 2 job(s) still queued" in n for n in c["notes"])
    assert any("casrl: seed 2 is running (2 episodes so far)" in n for n in c["notes"])

    fin = by_method(run(database, curves, exp_id, include="finished"))["casrl"]
    assert fin["n"] == [2, 2, 1, 2] and fin["mean"] == [2.0, 3.0, 3.0, 5.0] and fin["seeds_used"] == 2


def test_heatmap_slices_the_3d_grid_by_hand(known: tuple[Database, str, dict]) -> None:
    database, exp_id, _ = known
    h = run(database, heatmap, exp_id, method="casrl", x="l", y="p_m", at={"c_m": 1.0})
    assert (h["x"]["name"], h["y"]["name"], h["fixed"]) == ("l", "p_m", {"c_m": 1.0})
    assert h["x"]["values"] == [0.2, 1.0] and h["y"]["values"] == [0.2, 1.0]
    m = by_method(h)["casrl"]
    # rows: p_m index; columns: l index.  Cells (l, p_m, c_m=1): seed 0 = 2, 4, 6, 8; seed 1: 10 at 0-0-1, 20 at 1-1-1
    assert m["mean"] == [[6.0, 6.0], [4.0, 14.0]]
    assert m["n"] == [[2, 1], [1, 2]] and m["episodes"] == [[2, 1], [1, 2]]
    assert m["std"][1][1] == pytest.approx(math.sqrt(72)) and m["std"][0][1] is None
    assert h["scale"] == {"min": 4.0, "max": 14.0}

    low = by_method(run(database, heatmap, exp_id, method="casrl", x="l", y="p_m", at={"c_m": 0.2}))["casrl"]
    assert low["mean"] == [[1.0, 5.0], [3.0, 7.0]] and low["n"] == [[1, 1], [1, 1]]
    other = run(database, heatmap, exp_id, method="casrl", x="c_m", y="l", at={"p_m": 1.0})
    assert by_method(other)["casrl"]["mean"] == [[3.0, 4.0], [7.0, 14.0]]
    both = run(database, heatmap, exp_id, x="l", y="p_m", at={"c_m": 1.0})
    assert [m["method"] for m in both["methods"]] == ["casrl", "pets"]
    assert by_method(both)["pets"]["n"] == [[0, 0], [0, 0]]  # no eval data yet: an empty grid, not an error
    with pytest.raises(ResultError, match="not on the grid"):
        run(database, heatmap, exp_id, at={"c_m": 0.5})
    with pytest.raises(ResultError, match="unknown parameter"):
        run(database, heatmap, exp_id, x="gravity")


def test_summary_and_model_error_by_hand(known: tuple[Database, str, dict]) -> None:
    database, exp_id, _ = known
    s = by_method(run(database, summary, exp_id, window=0.25))
    casrl = s["casrl"]
    assert casrl["early_window"] == [0, 1] and casrl["final_window"] == [3, 4]
    assert casrl["final_return"]["n"] == 2 and casrl["final_return"]["mean"] == 5.0  # seed 2 has not reached episode 3
    assert casrl["final_return"]["std"] == pytest.approx(math.sqrt(2))
    assert casrl["violation_rate"]["mean"] == pytest.approx((0.25 + 0.2 + 0.4) / 3)
    assert casrl["violation_rate"]["std"] == pytest.approx(np.std([0.25, 0.2, 0.4], ddof=1))
    assert casrl["early_violation_rate"]["mean"] == pytest.approx(0.2)
    assert casrl["early_violation_rate"]["std"] == pytest.approx(math.sqrt(0.07))
    assert casrl["eval_return"]["n"] == 2 and casrl["eval_return"]["mean"] == pytest.approx((4.5 + 15.0) / 2)
    assert s["pets"]["final_return"]["n"] == 0 and s["pets"]["early_violation_rate"]["mean"] == 0.5

    me = by_method(run(database, model_error, exp_id))
    safe = me["casrl"]["phases"]["adapt"]["mse_safe"]
    assert (safe["n"], safe["mean"], safe["episodes"]) == (2, pytest.approx(0.3), 4)
    assert safe["std"] == pytest.approx(math.sqrt(0.02))
    assert me["casrl"]["phases"]["adapt"]["mse_unsafe"]["n"] == 0  # never unsafe: no value, not zero


def test_the_cache_follows_new_and_replayed_writes(known: tuple[Database, str, dict]) -> None:
    database, exp_id, ids = known
    cache = MetricCache()
    first = run(database, curves, exp_id, cache)
    assert by_method(first)["casrl"]["n"][2] == 1
    with database.write() as s:  # a replayed episode 1 (different value: ignored) and a new episode 2
        write_records(s, exp_id, ids[("casrl", 2)], [
            {"phase": "adapt", "episode": 1, "cell": None, "params": {}, "metrics": {"return": 600.0}},
            {"phase": "adapt", "episode": 2, "cell": None, "params": {}, "metrics": {"return": 7.0}},
        ])
    after = run(database, curves, exp_id, cache)
    fresh = run(database, curves, exp_id, MetricCache(enabled=False))
    casrl = by_method(after)["casrl"]
    assert casrl["n"][2] == 2 and casrl["mean"][2] == 5.0 and casrl["mean"][1] == 4.0  # first write wins
    assert after["methods"] == fresh["methods"] and after["seq"] == fresh["seq"] > first["seq"]
    assert by_method(run(database, curves, exp_id, cache))["casrl"]["mean"] == casrl["mean"]


def test_cost_counts_each_stored_episode_once_times_its_threads(database: Database, settings: Settings) -> None:
    """Core-hours from the episodes' wall_s: a replayed episode (a crash's rerun) is not counted twice."""
    from service.results.cost import cost

    spec = ExperimentSpec.model_validate({**KNOWN_SPEC, "seeds": 2, "resources": {"threads": 2}})
    with database.write() as s:
        exp_id = create_experiment(s, spec, settings).experiment.id
    ids = {(j.method, j.seed): j.id for j in _jobs(database, exp_id)}
    rec = lambda phase, ep, wall: {"phase": phase, "episode": ep, "cell": None, "params": {},  # noqa: E731
                                   "metrics": {"return": 1.0, "wall_s": wall}}
    with database.write() as s:
        t.claim(s, ids[("casrl", 0)], 1, "w")
        write_records(s, exp_id, ids[("casrl", 0)], [rec("pretrain", 0, 900.0), rec("adapt", 0, 1800.0)])
        write_records(s, exp_id, ids[("casrl", 0)], [rec("adapt", 0, 1800.0)])  # the same episode again
        t.claim(s, ids[("casrl", 1)], 1, "w")
        write_records(s, exp_id, ids[("casrl", 1)], [rec("adapt", 0, 3600.0)])
    out = by_method(run(database, cost, exp_id))
    casrl = out["casrl"]
    assert casrl["core_hours"] == pytest.approx(2 * (0.25 + 0.5 + 1.0))  # 2 threads per job
    assert casrl["core_hours_by_phase"] == pytest.approx({"pretrain": 0.5, "adapt": 3.0})
    assert casrl["jobs_timed"] == 2 and casrl["core_hours_per_job"] == pytest.approx(1.75)
    assert out["pets"]["core_hours"] == 0.0 and out["pets"]["core_hours_per_job"] is None
    assert by_method(run(database, cost, exp_id, include="finished"))["casrl"]["jobs_timed"] == 0


def test_cost_estimates_what_is_left_from_the_finished_jobs(database: Database, settings: Settings) -> None:
    """Remaining, per phase: the finished jobs' episodes there less those stored, times their mean cost per episode."""
    from service.cli.tables import remaining_line
    from service.results.cost import cost, wall_hours_at_least

    spec = ExperimentSpec.model_validate({**KNOWN_SPEC, "seeds": 4, "resources": {"threads": 2}})
    with database.write() as s:
        exp_id = create_experiment(s, spec, settings).experiment.id
    jobs = {(j.method, j.seed): j.id for j in _jobs(database, exp_id)}
    rec = lambda phase, ep, wall: {"phase": phase, "episode": ep, "cell": None, "params": {},  # noqa: E731
                                   "metrics": {"return": 1.0, "wall_s": wall}}
    with database.write() as s:
        # two finished casrl jobs, 2 pre-training and 2 adaptive episodes each, 2 threads:
        # seed 0: 2 x (900 + 900 + 1800 + 1800) s = 3 core-h; seed 1: 2 x (900 + 900 + 3600 + 3600) s = 5 core-h
        for seed, adapt_s in ((0, 1800.0), (1, 3600.0)):
            t.claim(s, jobs[("casrl", seed)], 1, "w")
            write_records(s, exp_id, jobs[("casrl", seed)],
                          [rec("pretrain", 0, 900.0), rec("pretrain", 1, 900.0), rec("adapt", 0, adapt_s), rec("adapt", 1, adapt_s)])
            t.finish(s, jobs[("casrl", seed)], 1, {})
        t.claim(s, jobs[("casrl", 2)], 1, "w")  # running: pre-training done, both adaptive episodes left
        write_records(s, exp_id, jobs[("casrl", 2)], [rec("pretrain", 0, 60.0), rec("pretrain", 1, 60.0)])
        t.claim(s, jobs[("pets", 0)], 1, "w")  # pets has no finished job: no estimate
        write_records(s, exp_id, jobs[("pets", 0)], [rec("adapt", 0, 600.0)])
    out = run(database, cost, exp_id)
    casrl, pets = by_method(out)["casrl"], by_method(out)["pets"]
    assert casrl["core_hours_per_finished_job"] == pytest.approx(4.0)
    assert casrl["core_hours_per_job"] == pytest.approx((3.0 + 5.0 + 240 / 3600) / 3, abs=1e-4)  # the running job counts here
    # per episode: pre-training 2 x 900 = 1800 core-s, adaptive 2 x (1800 + 3600) / 2 = 5400 core-s
    # seed 2: 2 adaptive episodes left = 3 core-h (1.5 h on its 2 threads); seed 3: everything = 4 core-h (2 h)
    assert casrl["jobs_unfinished"] == 2
    assert casrl["core_hours_remaining"] == pytest.approx(7.0) and casrl["job_hours_remaining"] == pytest.approx(3.5)
    assert casrl["longest_job_remaining_h"] == pytest.approx(2.0)
    assert pets["jobs_unfinished"] == 4 and pets["core_hours_remaining"] is None and pets["longest_job_remaining_h"] is None
    assert out["jobs_unfinished"] == 6 and out["jobs_unestimated"] == 4
    assert (out["core_hours_remaining"], out["job_hours_remaining"], out["longest_job_remaining_h"]) == (
        pytest.approx(7.0), pytest.approx(3.5), pytest.approx(2.0))
    assert wall_hours_at_least(3.5, 2.0, 1) == 3.5 and wall_hours_at_least(3.5, 2.0, 8) == 2.0
    assert remaining_line(out, 2) == ("remaining: 6 unfinished jobs: about 7.00 core-h for 2, at least 2.00 h on the "
                                      "2 live workers; 4 without an estimate (no finished job of their method yet)")
    assert by_method(run(database, cost, exp_id, include="finished"))["casrl"]["core_hours_remaining"] == casrl["core_hours_remaining"]
