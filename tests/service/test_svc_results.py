"""The results endpoints over HTTP on an experiment with partial data (running, failed, queued jobs)."""

from __future__ import annotations

import csv
import io
import json
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient
from PIL import Image
from sqlalchemy import func, select

from service.results import exports
from service.api.app import create_app
from service.core.settings import Settings
from service.core.db import Database
from service.core.models import Metric
from service.experiments.submit import create_experiment
from test_svc_aggregate import build_known

MISSING = "exp_0000000000000000"


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c


@pytest.fixture
def exp_id(database: Database, settings: Settings) -> str:
    return build_known(database, settings)[0]


def _png(data: bytes) -> tuple[int, int]:
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    img = Image.open(io.BytesIO(data))
    img.verify()
    return img.size


def _svg(data: bytes) -> ET.Element:
    root = ET.fromstring(data)
    assert root.tag.endswith("svg")
    return root


def test_aggregates_on_partial_data(client: TestClient, exp_id: str) -> None:
    c = client.get(f"/experiments/{exp_id}/curves", params={"metric": "return", "phase": "adapt"})
    assert c.status_code == 200, c.text
    casrl = {m["method"]: m for m in c.json()["methods"]}["casrl"]
    assert casrl["n"] == [3, 3, 1, 2] and "Student-t" in c.json()["ci"]
    v = client.get(f"/experiments/{exp_id}/curves", params={"metric": "violation_rate", "include": "finished"})
    assert {m["method"]: m for m in v.json()["methods"]}["pets"]["seeds_used"] == 0
    h = client.get(f"/experiments/{exp_id}/heatmap", params={"metric": "return", "method": "casrl", "x": "l", "y": "p_m", "at": "c_m=1"})
    assert h.status_code == 200, h.text
    assert h.json()["methods"][0]["mean"] == [[6.0, 6.0], [4.0, 14.0]]
    default = client.get(f"/experiments/{exp_id}/heatmap").json()  # default axes: the first two varied
    assert (default["x"]["name"], default["y"]["name"]) == ("l", "p_m") and set(default["fixed"]) == {"c_m"}
    me = client.get(f"/experiments/{exp_id}/model-error")
    assert me.status_code == 200 and {m["method"] for m in me.json()["methods"]} == {"casrl", "pets"}
    s = client.get(f"/experiments/{exp_id}/summary", params={"window": 0.25})
    assert s.status_code == 200
    row = {m["method"]: m for m in s.json()["methods"]}["casrl"]
    assert row["final_return"]["mean"] == 5.0 and set(s.json()["definitions"]) >= {"final_return", "early_violation_rate"}


def test_bad_requests_name_the_problem(client: TestClient, exp_id: str) -> None:
    for path in ("curves", "heatmap", "model-error", "summary", "curves.png", "heatmap.svg", "metrics.csv", "events"):
        assert client.get(f"/experiments/{MISSING}/{path}").status_code == 404, path
    r = client.get(f"/experiments/{exp_id}/heatmap", params={"at": "c_m=0.5"})
    assert r.status_code == 422 and "not on the grid" in r.json()["detail"]
    assert client.get(f"/experiments/{exp_id}/heatmap", params={"x": "nope"}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/heatmap", params={"x": "l", "y": "l"}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/heatmap", params={"at": "c_m"}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/curves", params={"phase": "warmup"}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/curves", params={"method": "zzz"}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/summary", params={"window": 0}).status_code == 422
    assert client.get(f"/experiments/{exp_id}/curves.gif").status_code == 422
    assert client.get(f"/experiments/{exp_id}/metrics.xlsx").status_code == 422


def test_figures_are_valid_png_and_svg(client: TestClient, exp_id: str) -> None:
    for name, params in (("curves", {}), ("heatmap", {"at": "c_m=1"}), ("model-error", {})):
        png = client.get(f"/experiments/{exp_id}/{name}.png", params=params)
        assert png.status_code == 200 and png.headers["content-type"] == "image/png", png.text[:200]
        w, h = _png(png.content)
        assert w > 400 and h > 200
        svg = client.get(f"/experiments/{exp_id}/{name}.svg", params=params)
        assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml")
        root = _svg(svg.content)
        assert len(list(root.iter())) > 50  # drawn, not an empty canvas
    heat = client.get(f"/experiments/{exp_id}/heatmap.svg", params={"at": "c_m=1"}).text
    assert "casrl" in heat and "pets" in heat  # side by side, one per method
    curves = client.get(f"/experiments/{exp_id}/curves.svg", params={"metric": "return,violation_rate,mse_safe"}).text
    assert "violation rate" in curves and "one-step MSE (safe)" in curves


def test_figures_of_an_experiment_without_data(client: TestClient, database: Database, settings: Settings) -> None:
    from service.experiments.spec import ExperimentSpec
    from service.core import jobs as t

    with database.write() as s:
        exp = create_experiment(s, ExperimentSpec.model_validate({"env": "cartpole", "methods": ["pets"]}), settings).experiment
    for name in ("curves", "heatmap", "model-error"):
        _png(client.get(f"/experiments/{exp.id}/{name}.png").content)
    assert client.get(f"/experiments/{exp.id}/curves").json()["methods"][0]["n"] == []


def test_exports_stream_every_metric_row(client: TestClient, exp_id: str, database: Database) -> None:
    with database.read() as s:
        stored = s.scalar(select(func.count()).select_from(Metric)) or 0
    r = client.get(f"/experiments/{exp_id}/metrics.csv")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    assert f'filename="{exp_id}-metrics.csv"' in r.headers["content-disposition"]
    rows = list(csv.DictReader(io.StringIO(r.text)))
    assert len(rows) == stored > 0 and list(rows[0]) == list(exports.COLUMNS)
    ret = [row for row in rows if row["method"] == "casrl" and row["seed"] == "1" and row["phase"] == "adapt" and row["name"] == "return"]
    assert [(row["episode"], row["value"]) for row in ret] == [("0", "3.0"), ("1", "4.0"), ("3", "6.0")]
    assert any(row["value"] == "" for row in rows)  # a non-finite value is an empty field

    lines = client.get(f"/experiments/{exp_id}/metrics.jsonl").text.splitlines()
    assert len(lines) == stored and json.loads(lines[0])["job_id"].startswith("job_")

    import pyarrow.parquet as pq

    p = client.get(f"/experiments/{exp_id}/metrics.parquet")
    assert p.status_code == 200 and p.content[:4] == b"PAR1"
    table = pq.read_table(io.BytesIO(p.content))
    assert table.num_rows == stored and table.column_names == list(exports.COLUMNS)
    assert table.column("value").null_count == sum(row["value"] == "" for row in rows)


def test_exports_are_produced_in_batches(exp_id: str, database: Database) -> None:
    chunks = list(exports.csv_stream(database, exp_id, batch=4))
    assert len(chunks) > 10  # one chunk per batch of 4 rows, never the whole set at once
    rows = sum(len(batch) for batch in exports._batches(database, exp_id, 1000))
    assert b"".join(chunks).decode().count("\n") == 1 + rows
    parts = list(exports.parquet_stream(database, exp_id, batch=10))
    assert len(parts) > 3 and parts[0][:4] == b"PAR1"


def test_the_openapi_document_lists_the_results(client: TestClient) -> None:
    paths = client.get("/openapi.json").json()["paths"]
    for path in ("curves", "curves.{fmt}", "heatmap", "heatmap.{fmt}", "model-error", "model-error.{fmt}", "summary",
                 "metrics.{fmt}", "events"):
        assert f"/experiments/{{experiment_id}}/{path}" in paths, path
    assert "/" not in paths  # the dashboard is a page, not an API operation


def _curve(name: str, means: list[float], band: float | None = None, planned: int | None = None, width: int = 200) -> dict[str, Any]:
    pad = [None] * (width - len(means))
    lo = [None if band is None else v - band for v in means]
    hi = [None if band is None else v + band for v in means]
    return {"method": name, "label": name, "episodes": list(range(width)), "n": [2] * len(means),
            "mean": means + pad, "ci_low": lo + pad, "ci_high": hi + pad, "planned_episodes": planned}


def test_a_curves_panel_keeps_the_common_budget_and_follows_the_means() -> None:
    """PCPO's 200 episodes beside 20 become its converged value; an n = 2 band does not set the y-axis."""
    from service.results.figures import plan_panel

    casrl = _curve("casrl", [10.0, 30.0, 20.0] * 6 + [10.0, 10.0], band=950.0, planned=20)
    pets = _curve("pets", [50.0] * 20, planned=20)
    pcpo = _curve("pcpo", [0.0] * 180 + [4.0] * 20, planned=200)
    plan = plan_panel({"methods": [casrl, pets, pcpo], "planned_episodes": 200})
    assert [m["method"] for m, _ in plan.curves] == ["casrl", "pets"]
    assert [(m["method"], v, n) for m, v, n in plan.converged] == [("pcpo", 4.0, 200)]  # its last 10 %
    assert plan.xlim == (-0.5, 19.5)
    low, high = plan.ylim
    assert -2.0 < low <= 0.0 and 50.0 < high < 70.0  # the means' range, not the ±950 band
    assert plan.clipped
    # two methods, one long: the lower median still splits them
    two = plan_panel({"methods": [casrl, pcpo], "planned_episodes": 200})
    assert [m["method"] for m, *_ in two.converged] == ["pcpo"] and two.xlim == (-0.5, 19.5)
    # running: PETS finished its 20 while CASRL has stored 3; planned budgets decide, not stored lengths
    running = plan_panel({"methods": [_curve("casrl", [1.0, 2.0, 3.0], planned=20), pets, _curve("maml", [1.0] * 5, planned=20)],
                          "planned_episodes": 20})
    assert running.converged == [] and running.xlim == (-0.5, 19.5)
    # a method between 1x and 2x the common budget stays a curve and stays in view
    mid = plan_panel({"methods": [pets, pets, _curve("x", [1.0] * 35, planned=35), pcpo], "planned_episodes": 200})
    assert [m["method"] for m, *_ in mid.converged] == ["pcpo"] and mid.xlim == (-0.5, 34.5)
    alone = plan_panel({"methods": [pets], "planned_episodes": 20})
    assert alone.converged == [] and alone.xlim == (-0.5, 19.5) and not alone.clipped
    flat = plan_panel({"methods": [_curve("casrl", [-3.0] * 20, planned=20)], "planned_episodes": 20})
    assert flat.ylim[0] < -3.0 < flat.ylim[1]  # a constant negative metric still gets an axis around it
    far = plan_panel({"methods": [_curve("casrl", [1000.0, 1001.0] * 10, planned=20)], "planned_episodes": 20})
    assert far.ylim[0] > 900.0  # far from 0, the floor is not pinned at 0
    assert plan_panel({"methods": [], "planned_episodes": 20}).ylim is None


def test_the_curves_legend_names_every_method_of_every_panel() -> None:
    """A method without a value in the first panel (PCPO has no model error) is still in the legend."""
    from service.results.figures import curves_figure

    first = {"metric": "mse_unsafe", "phase": "adapt", "methods": [_curve("casrl", [0.1] * 20, planned=20)], "planned_episodes": 20}
    second = {"metric": "return", "phase": "adapt", "planned_episodes": 200,
              "methods": [_curve("casrl", [5.0] * 20, planned=20), _curve("pcpo", [3.0] * 200, planned=200)]}
    svg = curves_figure([first, second], "svg").decode()
    assert "pcpo (n=2): last 10 % of 200 episodes" in svg and "casrl (n=2)" in svg
