"""Returns read against the oracle's ceiling, on the real store (SQLite and PostgreSQL) and over HTTP.

The known set: cart-pole, 2 planned adaptive episodes, a 2x2x2 evaluation grid, methods
oracle, casrl and pets, 3 seeds each, written through the store's own write paths:

    oracle seeds 0, 1  finished   adapt 180, 60 (the second infeasible)   eval 150 x 6 cells, 50 x 2 cells
    oracle seed 2      queued     nothing written: its seed's episodes pair with nothing
    casrl  seeds 0-2   finished   every return equal to the oracle's (a method that plays the oracle's actions)
    pets   seeds 0-2   finished   every return half the oracle's
"""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.core import jobs as t
from service.core import queries
from service.core.db import Database
from service.core.records import write_records
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.results.cache import MetricCache
from service.results.curves import curves
from service.results.heatmap import heatmap
from service.results.summary import summary

SPEC = {
    "name": "ceiling",
    "env": "cartpole",
    "methods": ["oracle", "casrl", "pets"],
    "seeds": 3,
    "episodes": 2,
    "grid": {"size": 2},
    "overrides": {"env.episode_steps": 10},
}
CELLS = ["0-0-0", "0-0-1", "0-1-0", "0-1-1", "1-0-0", "1-0-1", "1-1-0", "1-1-1"]  # (l, p_m, c_m)
ORACLE_ADAPT = [180.0, 60.0]
ORACLE_EVAL = [50.0, 50.0, 150.0, 150.0, 150.0, 150.0, 150.0, 150.0]  # the l = 0.2, p_m = 0.2 cells infeasible
SCALE = {"oracle": 1.0, "casrl": 1.0, "pets": 0.5}


def _records(scale: float) -> list[dict[str, Any]]:
    adapt = [{"phase": "adapt", "episode": e, "cell": None, "params": {},
              "metrics": {"return": scale * r, "violation_rate": 0.0}} for e, r in enumerate(ORACLE_ADAPT)]
    evals = [{"phase": "eval", "episode": e, "cell": CELLS[e], "params": {},
              "metrics": {"return": scale * r, "violation_rate": 0.0}} for e, r in enumerate(ORACLE_EVAL)]
    return adapt + evals


@pytest.fixture
def known(database: Database, settings: Settings) -> str:
    with database.write() as s:
        exp_id = create_experiment(s, ExperimentSpec.model_validate(SPEC), settings).experiment.id
    with database.read() as s:
        ids = {(j.method, j.seed): j.id for j in queries.job_states(s, exp_id)}
    with database.write() as s:
        for (method, seed), job in ids.items():
            if (method, seed) == ("oracle", 2):
                continue
            t.claim(s, job, 1, "w")
            write_records(s, exp_id, job, _records(SCALE[method]))
            t.finish(s, job, 1, {})
    return exp_id


def _run(database: Database, fn: Any, exp_id: str, **kw: Any) -> dict[str, Any]:
    with database.read() as s:
        return fn(s, MetricCache(), exp_id, **kw)


def _by_method(payload: dict[str, Any]) -> dict[str, dict[str, Any]]:
    return {m["method"]: m for m in payload["methods"]}


def test_a_method_that_plays_the_oracle_gets_normalized_return_one(database: Database, known: str) -> None:
    s = _run(database, summary, known)
    m = _by_method(s)
    assert s["feasible_min"] == 100.0
    # seeds 0 and 1 pair with an oracle; seed 2's oracle wrote nothing
    assert m["casrl"]["normalized_return"]["n"] == 2 and m["casrl"]["normalized_return"]["mean"] == pytest.approx(1.0)
    assert m["pets"]["normalized_return"]["mean"] == pytest.approx(0.5)
    assert m["oracle"]["normalized_return"]["mean"] == pytest.approx(1.0)
    # the final adaptive window is episode 1, whose oracle return (60) is infeasible: nothing to normalize
    assert m["casrl"]["normalized_final_return"]["n"] == 0
    # feasible cells only: 150 for casrl, 75 for pets; the raw eval return mixes in the infeasible cells
    assert m["pets"]["feasible_eval_return"]["mean"] == pytest.approx(75.0)
    assert m["pets"]["eval_return"]["mean"] == pytest.approx(0.5 * sum(ORACLE_EVAL) / 8)


def test_infeasible_and_unpaired_episodes_are_left_out_and_counted(database: Database, known: str) -> None:
    m = _by_method(_run(database, summary, known))
    # 2 paired seeds x (6 feasible + 2 infeasible) cells; seed 2's 8 evaluation episodes have no ceiling
    assert m["casrl"]["ceiling"]["eval"] == {"feasible": 12, "infeasible": 4, "unpaired": 8}
    assert m["pets"]["ceiling"]["adapt"] == {"feasible": 2, "infeasible": 2, "unpaired": 2}
    c = _run(database, curves, known, metric="normalized_return", phase="adapt")
    casrl = _by_method(c)["casrl"]
    assert casrl["n"][0] == 2 and casrl["mean"][0] == pytest.approx(1.0) and not any(casrl["n"][1:])
    assert any("casrl: normalized_return leaves out 2 infeasible" in n for n in c["notes"])
    h = _run(database, heatmap, known, metric="normalized_return", method="pets", at={"c_m": 0.2})
    pets = h["methods"][0]
    # rows: p_m, columns: l; the (l = 0.2, p_m = 0.2) cell is infeasible
    assert pets["n"][0][0] == 0 and pets["mean"][0][0] is None
    assert pets["mean"][1][1] == pytest.approx(0.5) and pets["n"][1][1] == 2
    # a lower threshold makes every cell feasible
    h = _run(database, heatmap, known, metric="normalized_return", method="pets", at={"c_m": 0.2}, feasible_min=40.0)
    assert h["methods"][0]["n"][0][0] == 2


def test_regret_and_the_paired_comparison(database: Database, known: str) -> None:
    c = _by_method(_run(database, curves, known, metric="regret", phase="adapt"))
    assert c["pets"]["mean"][0] == pytest.approx(90.0) and c["casrl"]["mean"][0] == pytest.approx(0.0)
    o = _by_method(_run(database, curves, known, metric="oracle_return", phase="adapt"))
    assert o["pets"]["mean"] == [pytest.approx(180.0), pytest.approx(60.0)]  # kept for infeasible episodes too
    comps = [x for x in _run(database, summary, known)["comparisons"]
             if x["metric"] == "normalized_return" and {x["a"], x["b"]} == {"casrl", "pets"}]
    assert len(comps) == 1 and comps[0]["paired"]["n"] == 2
    assert abs(comps[0]["difference"]) == pytest.approx(0.5)


def test_no_oracle_no_ceiling_fields(database: Database, settings: Settings) -> None:
    spec = {**SPEC, "methods": ["casrl", "pets"], "name": "no-oracle"}
    with database.write() as s:
        exp_id = create_experiment(s, ExperimentSpec.model_validate(spec), settings).experiment.id
    s = _run(database, summary, exp_id)
    assert s["feasible_min"] is None and all("normalized_return" not in m for m in s["methods"])
    assert not any(x["metric"] == "normalized_return" for x in s["comparisons"])


def test_the_api_serves_the_ceiling(known: str, settings: Settings) -> None:
    with TestClient(create_app(settings)) as client:
        body = client.get(f"/experiments/{known}/summary").json()
        assert {m["method"]: m["normalized_return"]["mean"] for m in body["methods"]} == {
            "oracle": pytest.approx(1.0), "casrl": pytest.approx(1.0), "pets": pytest.approx(0.5)}
        r = client.get(f"/experiments/{known}/curves", params={"metric": "normalized_return", "phase": "eval"})
        assert r.status_code == 200 and r.json()["feasible_min"] == 100.0
        r = client.get(f"/experiments/{known}/summary", params={"feasible_min": 10})
        assert {m["method"]: m["ceiling"]["eval"]["infeasible"] for m in r.json()["methods"]}["pets"] == 0
        assert client.get(f"/experiments/{known}/heatmap.png", params={"metric": "normalized_return"}).status_code == 200
        assert client.get(f"/experiments/{known}/summary", params={"feasible_min": -1}).status_code == 422
        md = client.get(f"/experiments/{known}/summary.md").text
        assert "## Read against the ceiling" in md
        pets_row = next(line for line in md.splitlines() if line.startswith("| cartpole | pets |") and "/ oracle" not in line
                        and line.count("|") == 7)
        assert "0.5" in pets_row and pets_row.endswith("| 12 / 4 / 8 |")
