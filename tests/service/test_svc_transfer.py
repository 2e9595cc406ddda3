"""casrl export / casrl import: every row survives a round trip between SQLite and PostgreSQL,
a second import changes nothing, a later export adds only what is new, an edited export
is refused, and ``casrl import`` + ``casrl report --store`` rebuild the figures and claims."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from sqlalchemy import func, select

from service.results import exports
from service.results.cache import MetricCache
from service.results.curves import curves
from service.results.heatmap import heatmap
from service.results.model_error import model_error
from service.results.summary import summary
from service.core.settings import Settings
from service.core.db import Database, migrate
from service.core.models import Episode, Experiment, Job, Metric
from service.core.records import write_records
from service.results.transfer import ExportError, export_experiment, import_export, open_export
from svc_helpers import ROOT, settings_env
from test_svc_aggregate import build_known


@pytest.fixture
def target_url(db_url: str, request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """The other kind of store than the source: SQLite -> PostgreSQL, PostgreSQL -> SQLite."""
    if db_url.startswith("sqlite"):
        from conftest import _truncate

        url = request.getfixturevalue("pg_url")
        _truncate(Database.from_url(url))
        return url
    url = f"sqlite:///{tmp_path / 'target.db'}"
    migrate(Database.from_url(url).engine)
    return url


def metric_rows(db: Database, exp_id: str) -> list[tuple]:
    with db.read() as s:
        return sorted(
            s.execute(
                select(Metric.job_id, Metric.phase, Metric.episode, Metric.cell, Metric.name, Metric.value)
                .join(Job, Job.id == Metric.job_id)
                .where(Job.experiment_id == exp_id)
            ).all(),
            key=lambda r: tuple("" if v is None else str(v) for v in r),
        )


def episode_rows(db: Database, exp_id: str) -> list[tuple]:
    with db.read() as s:
        rows = s.execute(
            select(Episode.job_id, Episode.phase, Episode.episode, Episode.cell, Episode.params)
            .join(Job, Job.id == Episode.job_id)
            .where(Job.experiment_id == exp_id)
        ).all()
    return sorted((r[0], r[1], r[2], r[3], json.dumps(r[4], sort_keys=True)) for r in rows)


def counts(db: Database) -> tuple[int, int, int, int]:
    with db.read() as s:
        return tuple(int(s.scalar(select(func.count()).select_from(t)) or 0) for t in (Experiment, Job, Metric, Episode))  # type: ignore[return-value]


def csv_bytes(db: Database, exp_id: str) -> bytes:
    return b"".join(exports.csv_stream(db, exp_id))


def test_round_trip_keeps_every_row_and_every_number(database: Database, settings: Settings, target_url: str, tmp_path: Path) -> None:
    exp_id, ids = build_known(database, settings)
    out = tmp_path / "export"
    manifest = export_experiment(database, exp_id, out)
    assert manifest["counts"]["metric_rows"] == len(metric_rows(database, exp_id)) > 0
    assert (out / "metrics.csv").read_bytes() == csv_bytes(database, exp_id)  # the service's export format
    jobs = json.loads((out / "jobs.json").read_text())
    assert all(j["config"]["adapt_episodes"] == 4 and len(j["run_key"]) == 64 for j in jobs)
    assert all(j["config_matches_run_key"] for j in jobs)
    from service.experiments.spec import load_spec_file

    with database.read() as s:
        assert load_spec_file(out / "spec.yaml").spec_hash() == s.get(Experiment, exp_id).spec_hash  # resubmittable as is

    target = Database.from_url(target_url)
    result = import_export(target, out)
    assert result.created and result.jobs_added == 6
    assert result.metric_rows_added == manifest["counts"]["metric_rows"]
    assert metric_rows(target, exp_id) == metric_rows(database, exp_id)  # every row, NULLs included
    assert episode_rows(target, exp_id) == episode_rows(database, exp_id)
    assert csv_bytes(target, exp_id) == csv_bytes(database, exp_id)
    # the spec file is the same after a pass through another store (JSONB and the manifest reorder keys)
    export_experiment(target, exp_id, tmp_path / "again")
    assert (tmp_path / "again" / "spec.yaml").read_text() == (out / "spec.yaml").read_text()
    assert (out / "spec.yaml").read_text().startswith("name: ")  # the spec model's field order
    with database.read() as s, target.read() as t:
        before = {j.id: j for j in s.scalars(select(Job).where(Job.experiment_id == exp_id))}
        after = {j.id: j for j in t.scalars(select(Job).where(Job.experiment_id == exp_id))}
    assert set(after) == set(before)
    for jid, j in before.items():
        want = "cancelled" if j.status in ("queued", "running") else j.status  # nothing executes them here
        assert after[jid].status == want, (j.method, j.seed)
        assert (after[jid].summary, after[jid].error if j.status == "failed" else None) == (
            j.summary, j.error if j.status == "failed" else None)
    # the results are the same numbers, computed from the imported store
    for fn, kw in ((summary, {"window": 0.25}), (curves, {"metric": "return"}),
                   (heatmap, {"metric": "return", "method": "casrl"}), (model_error, {})):
        with database.read() as s, target.read() as t:
            a, b = fn(s, MetricCache(), exp_id, **kw), fn(t, MetricCache(), exp_id, **kw)
        a.pop("seq"), b.pop("seq")
        if fn is not summary:
            for m in a["methods"] + b["methods"]:
                m.pop("status", None), m.pop("jobs", None)
            a.pop("notes", None), b.pop("notes", None)
        else:
            for m in a["methods"] + b["methods"]:
                m.pop("status")
        assert a == b, fn.__name__

    # importing twice changes nothing, not even the event log
    with target.read() as t:
        seq = t.scalar(select(Experiment.event_seq).where(Experiment.id == exp_id))
    before_counts = counts(target)
    again = import_export(target, out)
    assert (again.created, again.jobs_added, again.jobs_updated, again.metric_rows_added, again.episode_rows_added) == (False, 0, 0, 0, 0)
    assert counts(target) == before_counts
    with target.read() as t:
        assert t.scalar(select(Experiment.event_seq).where(Experiment.id == exp_id)) == seq


def test_a_later_export_adds_only_new_rows_and_live_caches_see_them(
    database: Database, settings: Settings, target_url: str, tmp_path: Path
) -> None:
    exp_id, ids = build_known(database, settings)
    export_experiment(database, exp_id, tmp_path / "e1")
    target = Database.from_url(target_url)
    import_export(target, tmp_path / "e1")
    cache = MetricCache()  # a running API's cache, filled before the second import
    with target.read() as t:
        assert curves(t, cache, exp_id, metric="return")["methods"][0]["n"][:2] == [3, 3]
    new = [{"phase": "adapt", "episode": 2, "cell": None, "params": {}, "metrics": {"return": 100.0, "violation_rate": 0.0}}]
    from service.core import jobs as t_

    with database.write() as s:
        write_records(s, exp_id, ids[("casrl", 2)], new)
        t_.finish(s, ids[("casrl", 2)], 1, {})
    export_experiment(database, exp_id, tmp_path / "e1")  # the same folder, overwritten
    result = import_export(target, tmp_path / "e1")
    assert (result.metric_rows_added, result.jobs_updated) == (2, 1)
    assert metric_rows(target, exp_id) == metric_rows(database, exp_id)
    with target.read() as t:
        assert t.get(Job, ids[("casrl", 2)]).status == "finished"
        live = curves(t, cache, exp_id, metric="return")
        fresh = curves(t, MetricCache(), exp_id, metric="return")
    assert live["methods"][0]["mean"] == fresh["methods"][0]["mean"]
    assert live["methods"][0]["n"][2] == 2  # seeds 0 and 2 now have episode 2


def test_an_edited_or_unfinished_export_is_refused(database: Database, settings: Settings, tmp_path: Path) -> None:
    exp_id, _ = build_known(database, settings)
    out = tmp_path / "export"
    export_experiment(database, exp_id, out)
    open_export(out)
    text = (out / "metrics.csv").read_text()
    (out / "metrics.csv").write_text(text.replace(",return,", ",return,9", 1))
    with pytest.raises(ExportError, match="SHA-256"):
        import_export(database, out)
    (out / "experiment.json").unlink()
    with pytest.raises(ExportError, match="did not finish"):
        import_export(database, out)


def test_import_then_report_rebuilds_figures_and_claims(database: Database, settings: Settings, tmp_path: Path) -> None:
    """The README's command, as real processes: casrl export, casrl import into a new store, casrl report --store."""
    exp_id, _ = build_known(database, settings)
    env = settings_env(settings)
    export_dir, report_dir = tmp_path / "export", tmp_path / "report"
    run = lambda *args, **extra: subprocess.run(  # noqa: E731
        [sys.executable, "-m", "service.cli", *args], cwd=ROOT, env={**env, **extra}, capture_output=True, text=True, timeout=300
    )
    r = run("export", exp_id, "--out", str(export_dir))
    assert r.returncode == 0, r.stderr
    fresh = f"sqlite:///{tmp_path / 'fresh.db'}"
    r = run("import", str(export_dir), DATABASE_URL=fresh)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == exp_id
    r = run("report", str(export_dir), "--store", "--out", str(report_dir), "--formats", "png", DATABASE_URL=fresh)
    assert r.returncode == 0, r.stderr
    names = {p.name for p in report_dir.iterdir()}
    assert {"summary.json", "summary.md", "claims.json", "claims.md", "cost.json", "curves-adapt.png", "heatmap-return.png", "model-error.png"} <= names
    claims_md = (report_dir / "claims.md").read_text()
    assert "| cartpole | C1 |" in claims_md and "not run" in claims_md  # maml is not in this experiment
    assert "| cartpole | casrl |" in (report_dir / "summary.md").read_text()
    summary = json.loads((report_dir / "summary.json").read_text())
    assert {m["method"] for m in summary["methods"]} == {"casrl", "pets"} and summary["comparisons"]
    # a study still running: --include finished reads only the jobs that stored their whole schedule
    from sqlalchemy import update

    from service.core.models import Job

    with Database.from_url(fresh).write() as s:
        s.execute(update(Job).where(Job.experiment_id == exp_id, Job.method == "pets").values(status="cancelled"))
    partial_dir = tmp_path / "partial"
    r = run("report", str(export_dir), "--store", "--include", "finished", "--out", str(partial_dir), "--formats", "png",
            DATABASE_URL=fresh)
    assert r.returncode == 0, r.stderr
    partial = {m["method"]: m for m in json.loads((partial_dir / "summary.json").read_text())["methods"]}
    every = {m["method"]: m for m in summary["methods"]}
    assert partial["pets"]["violation_rate"]["n"] == 0 < every["pets"]["violation_rate"]["n"]
    assert 0 < partial["casrl"]["violation_rate"]["n"] <= every["casrl"]["violation_rate"]["n"]


def test_export_and_import_over_http(database: Database, settings: Settings, target_url: str, tmp_path: Path) -> None:
    """GET /experiments/{id}/export.tar.gz from one service, PUT it to another."""
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from svc_helpers import make_settings

    exp_id, _ = build_known(database, settings)
    target_settings = make_settings(tmp_path / "other", target_url, settings.redis_url)
    with TestClient(create_app(settings)) as source, TestClient(create_app(target_settings)) as target:
        archive = source.get(f"/experiments/{exp_id}/export.tar.gz")
        assert archive.status_code == 200 and archive.headers["content-type"] == "application/gzip"
        assert source.get("/experiments/exp_0000000000000000/export.tar.gz").status_code == 404
        url = f"/experiments/{exp_id}/export.tar.gz"
        first = target.put(url, content=archive.content, headers={"content-type": "application/gzip"})
        assert first.status_code == 200, first.text
        assert first.json()["created"] is True and first.json()["metric_rows_added"] == len(metric_rows(database, exp_id))
        again = target.put(url, content=archive.content)
        assert (again.json()["created"], again.json()["metric_rows_added"], again.json()["jobs_added"]) == (False, 0, 0)
        assert target.put(url, content=b"not a tar").status_code == 422
        wrong = target.put("/experiments/exp_0000000000000000/export.tar.gz", content=archive.content)
        assert wrong.status_code == 422 and "not exp_0000000000000000" in wrong.json()["detail"]
        assert target.get(f"/experiments/{exp_id}/metrics.csv").content == source.get(f"/experiments/{exp_id}/metrics.csv").content
    assert metric_rows(Database.from_url(target_url), exp_id) == metric_rows(database, exp_id)
