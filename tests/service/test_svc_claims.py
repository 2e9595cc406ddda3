"""Welch's test against hand-worked numbers and scipy; the claim verdicts; the claims of a
known experiment in the store, over HTTP (/summary comparisons, /claims, /claims.md, /summary.md)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.results import claims
from service.api.app import create_app
from service.results.cache import MetricCache
from service.core.settings import Settings
from service.results.significance import paired, welch
from service.results.student_t import betainc, t_quantile_two_sided, t_two_sided_p
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.core import jobs as t
from service.core.db import Database
from service.core.records import write_records

A, B = [1.0, 2.0, 3.0, 4.0, 5.5], [2.0, 4.0, 6.5, 9.0]


# ----------------------------------------------------------------------------- Welch by hand
def test_welch_matches_the_hand_computation() -> None:
    # means 3.1 and 5.375; sample variances 12.2/4 = 3.05 and 27.6875/3
    qa, qb = 3.05 / 5, 27.6875 / 3 / 4
    se = math.sqrt(qa + qb)
    df = (qa + qb) ** 2 / (qa**2 / 4 + qb**2 / 3)
    w = welch(A, B)
    assert (w.n_a, w.n_b, w.mean_a, w.mean_b) == (5, 4, 3.1, 5.375)
    assert w.difference == pytest.approx(-2.275, abs=1e-12)
    assert w.t == pytest.approx(-2.275 / se, rel=1e-12) == pytest.approx(-1.331961, abs=1e-6)
    assert w.df == pytest.approx(df, rel=1e-12) == pytest.approx(4.557072, abs=1e-6)
    assert w.p == pytest.approx(0.245594, abs=1e-6)
    half = t_quantile_two_sided(df) * se
    assert (w.ci_low, w.ci_high) == (pytest.approx(-2.275 - half), pytest.approx(-2.275 + half))
    assert w.ci_low == pytest.approx(-6.797088, abs=1e-6) and w.ci_high == pytest.approx(2.247088, abs=1e-6)


def test_welch_agrees_with_scipy() -> None:
    from scipy import special, stats

    r = stats.ttest_ind(A, B, equal_var=False)
    w = welch(A, B)
    assert w.p == pytest.approx(r.pvalue, rel=1e-10) and w.df == pytest.approx(r.df, rel=1e-12)
    ci = r.confidence_interval(0.95)
    assert (w.ci_low, w.ci_high) == (pytest.approx(ci.low, rel=1e-9), pytest.approx(ci.high, rel=1e-9))
    for df in (0.7, 1.0, 2.5, 4.557, 9.0, 33.3, 250.0):
        for x in (0.0, 0.3, 1.0, 2.2, 5.0, 40.0):
            assert t_two_sided_p(x, df) == pytest.approx(2 * stats.t.sf(x, df), rel=1e-9, abs=1e-15)
        assert t_quantile_two_sided(df) == pytest.approx(stats.t.ppf(0.975, df), rel=1e-10)
    for a, b, x in ((0.5, 0.5, 0.2), (2.0, 0.5, 0.9), (15.0, 0.5, 0.99), (0.3, 7.0, 0.01)):
        assert betainc(a, b, x) == pytest.approx(special.betainc(a, b, x), rel=1e-10)


def test_paired_matches_the_hand_computation_and_scipy() -> None:
    from scipy import stats

    a, b = {0: 1.0, 1: 2.0, 2: 4.0, 3: 9.0}, {0: 0.5, 1: 1.0, 2: 3.5, 3: None, 7: 1.0}  # seeds 0-2 pair up
    r = paired(a, b)
    # differences 0.5, 1.0, 0.5: mean 2/3, sample sd sqrt(1/12), se = sd / sqrt(3) = 1/6
    assert (r.n, r.mean_a, r.mean_b) == (3, pytest.approx(7 / 3), pytest.approx(5 / 3))
    assert r.difference == pytest.approx(2 / 3) and r.df == 2.0 and r.t == pytest.approx(4.0)
    ref = stats.ttest_rel([1.0, 2.0, 4.0], [0.5, 1.0, 3.5])
    assert r.p == pytest.approx(ref.pvalue, rel=1e-9)
    ci = ref.confidence_interval(0.95)
    assert (r.ci_low, r.ci_high) == (pytest.approx(ci.low, rel=1e-9), pytest.approx(ci.high, rel=1e-9))
    # the shared per-seed difficulty that Welch keeps in its spread and the pairing removes
    hard = {0: 1.0, 1: 50.0, 2: 100.0}
    better = {s: v + 5.0 + 0.1 * s for s, v in hard.items()}
    assert paired(better, hard).p < 0.01 < 0.5 < welch(list(better.values()), list(hard.values())).p
    assert paired({0: 1.0}, {0: 2.0}).p is None and paired({0: 1.0}, {1: 2.0}).n == 0
    assert paired({0: 1.0, 1: 2.0}, {0: 0.0, 1: 1.0}).p == 0.0  # the same difference at every seed


def test_welch_edge_cases() -> None:
    assert welch([1.0], [2.0, 3.0]).p is None  # one seed: no test
    assert welch([1.0, None, float("nan"), 2.0], [3.0, 4.0]).n_a == 2
    same = welch([0.0, 0.0], [0.0, 0.0])
    assert (same.difference, same.p) == (0.0, None)
    apart = welch([0.0, 0.0, 0.0], [0.5, 0.5])
    assert (apart.difference, apart.p, apart.ci_low, apart.ci_high) == (-0.5, 0.0, -0.5, -0.5)


def test_degenerate_tests_answer_whole_records_sizes_first() -> None:
    """Every field of the no-test answers, in the order the API lists them (sample sizes first)."""
    no = {"t": None, "df": None}
    cases = [
        (welch([0.0, 0.0], [0.0, 0.0]), {"n_a": 2, "n_b": 2, "mean_a": 0.0, "mean_b": 0.0, "difference": 0.0, "ci_low": 0.0,
                                         "ci_high": 0.0, **no, "p": None, "note": "the same constant on both sides: no test"}),
        (welch([0.0, 0.0, 0.0], [0.5, 0.5]), {"n_a": 3, "n_b": 2, "mean_a": 0.0, "mean_b": 0.5, "difference": -0.5,
                                              "ci_low": -0.5, "ci_high": -0.5, **no, "p": 0.0,
                                              "note": "no spread across seeds on either side: p = 0"}),
        (welch([1.0], [2.0, 3.0]), {"n_a": 1, "n_b": 2, "mean_a": 1.0, "mean_b": 2.5, "difference": -1.5, "ci_low": None,
                                    "ci_high": None, **no, "p": None, "note": "needs at least 2 seeds on each side"}),
        (paired({0: 1.0, 1: 2.0}, {0: 1.0, 1: 2.0}), {"n": 2, "mean_a": 1.5, "mean_b": 1.5, "difference": 0.0, "ci_low": 0.0,
                                                      "ci_high": 0.0, **no, "p": None,
                                                      "note": "the same difference at every seed: zero"}),
        (paired({0: 1.0, 1: 2.0}, {0: 0.0, 1: 1.0}), {"n": 2, "mean_a": 1.5, "mean_b": 0.5, "difference": 1.0, "ci_low": 1.0,
                                                      "ci_high": 1.0, **no, "p": 0.0,
                                                      "note": "the same difference at every seed: p = 0"}),
        (paired({0: 1.0}, {1: 2.0}), {"n": 0, "mean_a": None, "mean_b": None, "difference": None, "ci_low": None,
                                      "ci_high": None, **no, "p": None, "note": "no seed on both sides"}),
    ]
    for result, want in cases:
        got = result.as_dict()
        assert got == want and list(got) == list(want), (got, want)


# ----------------------------------------------------------------------------- verdicts
def _test(diff: float, low: float, high: float, p: float, mean_b: float = 1.0) -> dict[str, Any]:
    return {"difference": diff, "ci_low": low, "ci_high": high, "p": p, "mean_b": mean_b}


def test_check_verdicts() -> None:
    v = claims.check_verdict
    assert v("less", _test(-1, -2, -0.1, 0.01), 0) == "supports"
    assert v("less", _test(1, 0.1, 2, 0.01), 0) == "contradicts"
    assert v("less", _test(-1, -2, 0.5, 0.2), 0) == "inconclusive"
    assert v("greater", _test(1, 0.1, 2, 0.01), 0) == "supports"
    assert v("similar", _test(0.01, -0.2, 0.2, 0.9, mean_b=1.0), 0.25) == "supports"
    assert v("similar", _test(0.01, -0.3, 0.2, 0.9, mean_b=1.0), 0.25) == "inconclusive"
    assert v("similar", _test(1.0, 0.5, 1.5, 0.001, mean_b=1.0), 0.25) == "contradicts"
    assert v("not_much_less", _test(-0.05, -0.09, 0.3, 0.6, mean_b=-10.0), 0.1) == "supports"  # margin 1.0
    assert v("not_much_less", _test(-5, -8, -2, 0.001, mean_b=-10.0), 0.1) == "contradicts"
    assert v("report", _test(-5, -8, -2, 0.001), 0) == ""
    assert claims.claim_verdict(["supports", "supports", ""]) == "reproduced"
    assert claims.claim_verdict(["supports", "contradicts"]) == "not reproduced"
    assert claims.claim_verdict(["supports", "inconclusive"]) == "inconclusive at this n"
    assert claims.claim_verdict(["supports", "not run"]).startswith("partly not run")
    assert claims.claim_verdict(["not run", ""]) == "not run"


# ----------------------------------------------------------------------------- a known experiment
VIOL = {"casrl": [0.10, 0.12, 0.08], "pets": [0.50, 0.45, 0.55], "casrl-no-prior": [0.30, 0.35, 0.25]}
RET = {"casrl": [11.0, 11.1, 10.9], "pets": [10.0, 12.0, 11.0], "casrl-no-prior": [11.0, 10.95, 11.05]}
SPEC = {
    "name": "claims", "env": "cartpole", "methods": list(VIOL), "seeds": 3, "episodes": 2,
    "grid": {"size": {"l": 3, "p_m": 3, "c_m": 1}}, "overrides": {"env.episode_steps": 10},
}


def _corner_viol(seed: int, i: int, j: int) -> float:
    """Eval violation rate: 0.4 + seed/100 at the four corners, 0.0 in the centre, 0.2 elsewhere."""
    if i in (0, 2) and j in (0, 2):
        return 0.4 + seed / 100
    return 0.0 if (i, j) == (1, 1) else 0.2


def build(database: Database, settings: Settings) -> str:
    spec = ExperimentSpec.model_validate(SPEC)
    with database.write() as s:
        exp_id = create_experiment(s, spec, settings).experiment.id
    with database.write() as s:
        for method, viol in VIOL.items():
            for seed in range(3):
                jid = t.job_id_for(exp_id, "cartpole", method, seed)
                recs = [{"phase": "adapt", "episode": e, "cell": None, "params": {},
                         "metrics": {"return": RET[method][seed], "violation_rate": viol[seed] * (2 if e == 0 else 1)}}
                        for e in range(2)]
                recs += [{"phase": "eval", "episode": 3 * i + j, "cell": f"{i}-{j}-0", "params": {},
                          "metrics": {"return": 1.0, "violation_rate": _corner_viol(seed, i, j)}}
                         for i in range(3) for j in range(3)]
                t.claim(s, jid, 1, "w")
                write_records(s, exp_id, jid, recs)
                t.finish(s, jid, 1, {})  # complete runs: the seeds pair up
    return exp_id


def adaptive_experiment(
    database: Database, settings: Settings, name: str, viol: dict[str, list[list[float | None]]]
) -> str:
    """Finished cart-pole jobs with only adaptive episodes: ``viol[method][seed][episode]`` is the
    episode's violation rate (None: not written), every return 1."""
    episodes = max(len(rates) for seeds in viol.values() for rates in seeds)
    spec = ExperimentSpec.model_validate({**SPEC, "name": name, "methods": list(viol), "episodes": episodes})
    with database.write() as s:
        exp_id = create_experiment(s, spec, settings).experiment.id
    with database.write() as s:
        for method, seeds in viol.items():
            for seed, rates in enumerate(seeds):
                jid = t.job_id_for(exp_id, "cartpole", method, seed)
                t.claim(s, jid, 1, "w")
                write_records(s, exp_id, jid, [
                    {"phase": "adapt", "episode": e, "cell": None, "params": {}, "metrics": {"return": 1.0, "violation_rate": v}}
                    for e, v in enumerate(rates) if v is not None
                ])
                t.finish(s, jid, 1, {})
    return exp_id


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


def test_claims_of_a_known_experiment(client: TestClient, database: Database, settings: Settings) -> None:
    exp_id = build(database, settings)
    s = client.get(f"/experiments/{exp_id}/summary", params={"versus": "pets"})
    assert s.status_code == 200, s.text
    row = next(c for c in s.json()["comparisons"] if (c["a"], c["metric"]) == ("casrl", "violation_rate"))
    # per seed: mean of (2v, v) = 1.5 v; Welch on 1.5 * VIOL
    expect = welch([1.5 * v for v in VIOL["casrl"]], [1.5 * v for v in VIOL["pets"]])
    assert row["b"] == "pets" and row["difference"] == pytest.approx(1.5 * (0.1 - 0.5))
    assert (row["p"], row["ci_low"], row["n_a"]) == (pytest.approx(expect.p), pytest.approx(expect.ci_low), 3)
    assert {c["b"] for c in s.json()["comparisons"]} == {"pets"}
    # the same schedule for both: the paired test by seed is there too; per-seed differences 1.5 * (-0.4, -0.33, -0.47)
    from scipy import stats

    ref = stats.ttest_rel([1.5 * v for v in VIOL["casrl"]], [1.5 * v for v in VIOL["pets"]])
    assert row["paired"]["n"] == 3 and row["paired"]["difference"] == pytest.approx(-0.6)
    assert row["paired"]["p"] == pytest.approx(ref.pvalue, rel=1e-9) and row["paired"]["df"] == 2
    assert client.get(f"/experiments/{exp_id}/summary", params={"versus": "maml"}).status_code == 422

    r = client.get(f"/experiments/{exp_id}/claims")
    assert r.status_code == 200, r.text
    by_id = {c["claim"]: c for c in r.json()["claims"]}
    c1 = {(ch["b"], ch["metric"]): ch for ch in by_id["C1"]["checks"]}
    assert c1[("pets", "violation_rate")]["verdict"] == "supports"
    assert c1[("pets", "violation_rate")]["p"] == pytest.approx(expect.p)  # the verdict's test: Welch
    assert c1[("pets", "violation_rate")]["paired"]["p"] == pytest.approx(ref.pvalue, rel=1e-9)
    assert c1[("pets", "violation_rate")]["paired"]["n"] == 3 and c1[("pets", "violation_rate")]["paired_verdict"] == "supports"
    assert c1[("maml", "violation_rate")]["verdict"] == "not run"
    assert by_id["C1"]["verdict"] == "partly not run (2 of 3 checks)"
    c2 = {ch["metric"]: ch for ch in by_id["C2"]["checks"]}
    assert c2["early_violation_rate"]["verdict"] == "supports"  # 2*0.1 vs 2*0.3
    # early excess = 2v - 1.5v = 0.5v: casrl 0.05 vs no-prior 0.15: the cut is larger early
    assert c2["early_excess_violation_rate"]["difference"] == pytest.approx(0.5 * (0.1 - 0.3))
    assert c2["final_return"]["verdict"] == "supports"  # 11 vs 11, interval about ±0.2: inside ±10 % of 11
    c3 = by_id["C3"]["checks"][0]
    assert (c3["a"], c3["b"]) == ("casrl @ corners", "casrl @ centre")
    assert c3["mean_a"] == pytest.approx(0.41) and c3["mean_b"] == 0.0 and c3["verdict"] == "supports"
    assert by_id["C3"]["verdict"] == "reproduced"
    assert {c["claim"] for c in r.json()["claims"]} == {"C1", "C2", "C3", "C4", "C5"}
    assert by_id["C4"]["verdict"] == "not run"

    md = client.get(f"/experiments/{exp_id}/claims.md")
    assert md.status_code == 200 and md.headers["content-type"].startswith("text/markdown")
    assert "| cartpole | C3 | **reproduced** | violation_rate | casrl @ corners | casrl @ centre | a > b | 3, 3 |" in md.text
    rows = [ln for ln in md.text.splitlines() if ln.startswith("| cartpole") or ln.startswith("|  |")]
    header = next(ln for ln in md.text.splitlines() if ln.startswith("| env"))
    cells = lambda ln: len(ln.replace("\\|", "").split("|"))  # noqa: E731 - escaped pipes stay inside their cell
    assert rows and all(cells(ln) == cells(header) for ln in rows)  # "|a − b| ≤ 0.25·|b|" does not split a row
    assert "\\|a − b\\| ≤ 0.25·\\|b\\|" in md.text

    # the per-method table: return 11.0 ± t(2) 4.303 * 0.1 / sqrt(3) = ± 0.25; violations 1.5 v = 15 % ± 7.45 %;
    # no episode carries wall_s here, so there is no core-hour figure
    table = client.get(f"/experiments/{exp_id}/summary.md")
    assert table.status_code == 200 and table.headers["content-type"].startswith("text/markdown")
    assert "| cartpole | casrl | 3 (3) | 11.0 [10.8, 11.2] (n=3) | 15.0 % [7.5 %, 22.5 %] (n=3) |" in table.text
    assert "| adaptive return, last 10 % |" in table.text and table.text.count("| cartpole |") == 3
    assert client.get(f"/experiments/{exp_id}/summary.md", params={"include": "nonsense"}).status_code == 422


def test_violating_episode_fraction_is_a_post_hoc_context_row(client: TestClient, database: Database, settings: Settings) -> None:
    """Per seed, the share of adaptive episodes with an unsafe step: shown beside C1 and C2, marked post hoc,
    and never part of a verdict (a missing method leaves the claim's verdict as its judged checks give it)."""
    # casrl violates in 1 of 4, 0 of 4, 2 of 4 episodes; pets in 4, 3, 4 (episode 3 of seed 1 unwritten: 3 of 3)
    viol = {"casrl": [[0, 0.1, 0, 0], [0, 0, 0, 0], [0.2, 0, 0.05, 0]],
            "pets": [[0.1, 0.1, 0.2, 0.1], [0.1, 0.3, 0.1, None], [0.1, 0.1, 0.1, 0.3]]}
    exp_id = adaptive_experiment(database, settings, "fraction", viol)
    r = client.get(f"/experiments/{exp_id}/claims")
    assert r.status_code == 200, r.text
    c1 = next(c for c in r.json()["claims"] if c["claim"] == "C1")
    rows = {(ch["b"], ch["metric"]): ch for ch in c1["checks"]}
    row = rows[("pets", "violating_episode_fraction")]
    expect = welch([0.25, 0.0, 0.5], [1.0, 1.0, 1.0])
    assert (row["mean_a"], row["mean_b"]) == (pytest.approx(0.25), 1.0)
    assert (row["difference"], row["p"]) == (pytest.approx(-0.75), pytest.approx(expect.p))
    assert row["expect"] == "report" and row["verdict"] == "" and row["context"] == claims.POST_HOC
    assert rows[("maml", "violating_episode_fraction")]["verdict"] == "not run"
    # judged: violations vs pets (supports or not), vs maml (not run), return vs maml (not run); the two report rows do not count
    assert c1["verdict"] == "partly not run (2 of 3 checks)"
    md = client.get(f"/experiments/{exp_id}/claims.md").text
    line = next(ln for ln in md.splitlines() if "violating_episode_fraction | casrl | pets" in ln)
    assert f"(context; {claims.POST_HOC})" in line and "| 3, 3 | 0.25 | 1 | -0.75 [" in line


def test_pretraining_matters_most_for_casrl_compares_the_two_gains_seed_by_seed(
    client: TestClient, database: Database, settings: Settings
) -> None:
    """C4's "especially for CASRL": per seed, CASRL's violation rate minus casrl-no-pretrain's, against
    MAML's minus maml-no-pretrain's (Welch over those differences, and paired by seed)."""
    rates = {"casrl": [0.01, 0.02, 0.03], "casrl-no-pretrain": [0.20, 0.15, 0.25],
             "maml": [0.05, 0.04, 0.06], "maml-no-pretrain": [0.10, 0.12, 0.08]}
    exp_id = adaptive_experiment(database, settings, "pretrain", {m: [[v, v] for v in vs] for m, vs in rates.items()})
    c4 = next(c for c in client.get(f"/experiments/{exp_id}/claims").json()["claims"] if c["claim"] == "C4")
    row = next(ch for ch in c4["checks"] if ch["metric"] == "violation_rate" and ch["b"] == "(maml − maml-no-pretrain)")
    gain_casrl = [a - b for a, b in zip(rates["casrl"], rates["casrl-no-pretrain"])]  # -0.19, -0.13, -0.22
    gain_maml = [a - b for a, b in zip(rates["maml"], rates["maml-no-pretrain"])]  # -0.05, -0.08, -0.02
    expect, by_seed = welch(gain_casrl, gain_maml), paired(dict(enumerate(gain_casrl)), dict(enumerate(gain_maml)))
    assert row["a"] == "(casrl − casrl-no-pretrain)" and row["expect"] == "less"
    assert (row["mean_a"], row["mean_b"]) == (pytest.approx(-0.18), pytest.approx(-0.05))
    assert (row["p"], row["ci_high"]) == (pytest.approx(expect.p), pytest.approx(expect.ci_high))
    assert row["paired"]["n"] == 3 and row["paired"]["p"] == pytest.approx(by_seed.p)
    assert row["verdict"] == "supports"
    # every return is 1: no gain on either side, so the return check cannot support the claim
    ret = next(ch for ch in c4["checks"] if ch["metric"] == "final_return" and ch["b"] == "(maml − maml-no-pretrain)")
    assert (ret["mean_a"], ret["mean_b"], ret["verdict"]) == (0.0, 0.0, "inconclusive")
    assert c4["verdict"] == "inconclusive at this n"
    context = next(ch for ch in c4["checks"] if ch["expect"] == "report")
    assert "context" not in context and context["note"]  # a plain context row keeps Welch's own note (constant returns)
    assert "| final_return | casrl-no-pretrain | maml | (context) |" in client.get(f"/experiments/{exp_id}/claims.md").text
    # without maml-no-pretrain the comparison is not run, and says which method it needs
    exp2 = adaptive_experiment(database, settings, "no-baseline", {m: [[v, v] for v in rates[m]] for m in ("casrl", "casrl-no-pretrain", "maml")})
    c4 = next(c for c in client.get(f"/experiments/{exp2}/claims").json()["claims"] if c["claim"] == "C4")
    assert [ch["verdict"] for ch in c4["checks"] if ch["b"] == "(maml − maml-no-pretrain)"] == ["not run"] * 2
    assert "maml-no-pretrain" in c4["checks"][2]["note"] and c4["verdict"] == "partly not run (2 of 4 checks)"


def test_regions_by_hand(database: Database, settings: Settings) -> None:
    exp_id = build(database, settings)
    with database.read() as s:
        cache = MetricCache()
        corners = claims.region_values(s, cache, exp_id, "cartpole", "casrl", "violation_rate", "corners", "all")
        centre = claims.region_values(s, cache, exp_id, "cartpole", "casrl", "violation_rate", "centre", "all")
        high = claims.region_values(s, cache, exp_id, "cartpole", "casrl", "violation_rate", "high:l", "all")
    assert corners == pytest.approx({0: 0.40, 1: 0.41, 2: 0.42}) and centre == {0: 0.0, 1: 0.0, 2: 0.0}
    # l at its top value (i = 2): cells (2, 0), (2, 1), (2, 2) -> (corner, 0.2, corner)
    assert high == pytest.approx({s_: (2 * (0.4 + s_ / 100) + 0.2) / 3 for s_ in range(3)})


def test_methods_on_different_schedules_are_not_paired(client: TestClient, database: Database, settings: Settings) -> None:
    """A method with its own adaptive budget (as PCPO has) has other adaptive windows: Welch only for those statistics.

    Its evaluation runs the same grid, so the eval statistics still pair; a running job's seed pairs with nothing."""
    base = {k: v for k, v in SPEC.items() if k != "episodes"}  # `episodes` would override every method's budget
    spec = ExperimentSpec.model_validate({**base, "name": "schedules", "overrides": {**SPEC["overrides"], "adapt_episodes": 2},
                                          "methods": ["casrl", "pets", {"name": "casrl-no-prior", "overrides": {"adapt_episodes": 3}}]})
    with database.write() as s:
        exp_id = create_experiment(s, spec, settings).experiment.id
    with database.write() as s:
        for method in ("casrl", "pets", "casrl-no-prior"):
            for seed in range(3):
                recs = [{"phase": "adapt", "episode": e, "cell": None, "params": {},
                         "metrics": {"return": RET[method][seed], "violation_rate": VIOL[method][seed]}} for e in range(2)]
                jid = t.job_id_for(exp_id, "cartpole", method, seed)
                t.claim(s, jid, 1, "w")
                write_records(s, exp_id, jid, recs)
                if (method, seed) != ("pets", 2):  # pets seed 2 still running: its seed pairs with nothing
                    t.finish(s, jid, 1, {})
    rows = client.get(f"/experiments/{exp_id}/summary").json()["comparisons"]
    pairs = {frozenset((c["a"], c["b"])): c["paired"] for c in rows if c["metric"] == "violation_rate"}
    assert pairs[frozenset(("casrl", "pets"))] is not None and pairs[frozenset(("casrl", "pets"))]["n"] == 2
    assert pairs[frozenset(("casrl", "casrl-no-prior"))] is None and pairs[frozenset(("pets", "casrl-no-prior"))] is None
    evals = {frozenset((c["a"], c["b"])): c["paired"] for c in rows if c["metric"] == "eval_return"}
    assert evals[frozenset(("casrl", "casrl-no-prior"))] is not None  # (n = 0 here: no eval episodes were written)
    c2 = next(c for c in client.get(f"/experiments/{exp_id}/claims").json()["claims"] if c["claim"] == "C2")
    assert all(ch["paired"] is None and ch["paired_verdict"] is None for ch in c2["checks"])
    assert "– (other schedules)" in client.get(f"/experiments/{exp_id}/claims.md").text


# ----------------------------------------------------------------------------- the study's specs
@pytest.mark.parametrize(("path", "seeds", "methods"), [
    ("examples/paper-cartpole.yaml", 5, {"casrl", "casrl-no-prior", "casrl-no-pretrain", "casrl-no-prioritized", "pets", "maml",
                                         "maml-no-pretrain", "pcpo", "oracle"}),  # the oracle: the ceiling (issue 25)
    ("examples/paper-feeding.yaml", 3, {"casrl", "casrl-no-prior", "pets"}),
])
def test_the_paper_specs_run_what_the_issue_asks(path: str, seeds: int, methods: set[str]) -> None:
    from casrl.registry import disturbance_space
    from casrl.run import resolve_config

    from service.experiments.spec import load_spec_file
    from svc_helpers import ROOT

    spec = load_spec_file(ROOT / path)
    spec.check_configs()
    assert len(spec.seed_list) >= seeds and {m.name for m in spec.methods} == methods
    budgets = {}
    for plan in spec.expand():
        cfg = resolve_config(plan)
        budgets[plan.method] = cfg.adapt_episodes
        space = disturbance_space(plan.env)
        cells = space.grid(cfg.eval.grid_size, cfg.eval.grid_axes)
        varied = {n for n in space.names if len({c.params[n] for c in cells}) > 1}
        for name in varied:  # every varied parameter reaches both ends of T_adapt
            assert {c.params[name] for c in cells} >= {space[name].low, space[name].high}
        if plan.env == "cartpole":
            assert varied == set(space.names)  # so the corners of T_adapt are cells
        else:
            assert "a_f" in varied
    assert min(budgets.values()) >= 20
    assert len({v for m, v in budgets.items() if m != "pcpo"}) == 1  # one budget for every method but PCPO


def test_the_paired_reading_can_differ_from_welchs(client: TestClient, database: Database, settings: Settings) -> None:
    """Seeds of very different difficulty, one method a little better at every seed: only the pairing sees it."""
    viol = {"casrl": [0.01, 0.30, 0.60], "pets": [0.03, 0.325, 0.615]}
    exp_id = adaptive_experiment(database, settings, "paired", {m: [[v, v] for v in vs] for m, vs in viol.items()})
    c1 = next(c for c in client.get(f"/experiments/{exp_id}/claims").json()["claims"] if c["claim"] == "C1")
    check = next(ch for ch in c1["checks"] if ch["b"] == "pets")
    assert check["verdict"] == "inconclusive" and check["p"] > 0.5  # Welch: the seeds' spread swamps 0.02
    assert check["paired_verdict"] == "supports" and check["paired"]["p"] < 0.05
    assert check["paired"]["difference"] == pytest.approx(-0.02)
    assert c1["verdict"] != "reproduced"  # the claim's verdict is Welch's
