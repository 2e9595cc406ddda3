"""``casrl up --resume``: a study whose store was lost continues from its committed exports.

Each folder is imported into the new stack's store and its spec submitted again before any
worker starts, so the queue the first worker sees is the paired order (seed by seed, the
experiments in the order given), finished jobs are kept, and a folder that is not an export
stops the stack with one line instead of starting it half-resumed.
"""

from __future__ import annotations

import re
import signal
from pathlib import Path

import httpx
import pytest
import redis

from service.core import jobs as t
from service.core.db import Database, migrate
from service.core.records import write_records
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from service.results.transfer import export_experiment
from svc_helpers import free_port, make_settings, reap, spawn_up, wait_until

VARIANT = {"name": "variant", "env": "cartpole", "methods": ["casrl", "pets"], "seeds": 2, "episodes": 2}
BASE = {"name": "base", "env": "cartpole", "methods": ["casrl"], "seeds": 2, "episodes": 2}


def _exported(settings: Settings, spec: dict, out: Path, finish: tuple[str, int] | None = None) -> dict[tuple[str, int], str]:
    """The experiment of ``spec`` in a store of its own, one job finished if asked, exported to ``out``."""
    database = Database.from_url(settings.resolved_database_url)
    migrate(database.engine)
    with database.write() as s:
        exp_id = create_experiment(s, ExperimentSpec.model_validate(spec), settings).experiment.id
    with database.read() as s:
        from service.core import queries

        ids = {(j.method, j.seed): j.id for j in queries.job_states(s, exp_id)}
    if finish is not None:
        with database.write() as s:
            t.claim(s, ids[finish], 1, "w")
            write_records(s, exp_id, ids[finish], [
                {"phase": "adapt", "episode": 0, "cell": None, "params": {}, "metrics": {"return": 12.5}}])
            t.finish(s, ids[finish], 1, {"final_return": 12.5})
    export_experiment(database, exp_id, out)
    return ids


@pytest.mark.timeout(180)
def test_up_resume_imports_resubmits_and_queues_the_pairs_seed_by_seed(tmp_path: Path, redis_url: str) -> None:
    variant = _exported(make_settings(tmp_path / "a", f"sqlite:///{tmp_path / 'a.db'}", redis_url), VARIANT,
                        tmp_path / "variant", finish=("casrl", 0))
    base = _exported(make_settings(tmp_path / "b", f"sqlite:///{tmp_path / 'b.db'}", redis_url), BASE, tmp_path / "base")
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    up = spawn_up(tmp_path, "--workers", "0", "--port", str(port),
                  "--resume", str(tmp_path / "variant"), "--resume", str(tmp_path / "base"))
    try:
        wait_until(lambda: "casrl up: API" in (tmp_path / "up.log").read_text(), timeout=120, interval=0.3,
                   what="casrl up to be serving")
        log = (tmp_path / "up.log").read_text()
        assert "kept 1 (finished)" in log and "casrl export" in log and "--follow" in log, log
        health = httpx.get(f"{url}/health", timeout=5).json()
        redis_port = re.search(r"embedded redis-server at redis://127\.0\.0\.1:(\d+)/0", log)
        assert redis_port is not None, log
        queue = redis.Redis(host="127.0.0.1", port=int(redis_port.group(1))).lrange(f"rq:queue:{health['queue_namespace']}:cpu", 0, -1)
        # seed 0: the variant's queued pets (its casrl finished), then the base; seed 1: the variant's pair, the base
        want = [variant["pets", 0], base["casrl", 0], variant["casrl", 1], variant["pets", 1], base["casrl", 1]]
        assert [q.decode().rsplit("-a", 1)[0] for q in queue] == want
        assert {e["name"] for e in httpx.get(f"{url}/experiments", timeout=5).json()["items"]} == {"variant", "base"}
        finished = httpx.get(f"{url}/jobs/{variant['casrl', 0]}", timeout=5).json()
        assert finished["status"] == "finished" and finished["summary"]["final_return"] == 12.5  # kept, not rerun
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 0
    finally:
        reap(up)


@pytest.mark.timeout(120)
def test_up_resume_of_a_folder_that_is_not_an_export_starts_nothing(tmp_path: Path) -> None:
    (tmp_path / "not-an-export").mkdir()
    up = spawn_up(tmp_path, "--workers", "1", "--port", str(free_port()), "--resume", str(tmp_path / "not-an-export"))
    try:
        assert up.wait(timeout=90) == 1
    finally:
        out = reap(up)
    assert "--resume" in out and "refused" in out and "experiment.json" in out, out
    assert not (tmp_path / "casrl-data" / "logs" / "worker-1.log").exists()  # refused before any worker started


@pytest.mark.timeout(120)
def test_up_resume_refuses_before_submitting_when_the_spec_would_resume_another_experiment(
    tmp_path: Path, redis_url: str
) -> None:
    """A newer experiment of the same name in the store would take the resubmission: refused, nothing left queued."""
    from sqlalchemy import func, select

    from service.core.models import Experiment, Job
    from service.results.transfer import import_export

    source = make_settings(tmp_path / "src", f"sqlite:///{tmp_path / 'src.db'}", redis_url)
    _exported(source, VARIANT, tmp_path / "older")
    _exported(source, VARIANT, tmp_path / "newer")  # the same spec again: a second experiment of that name
    (tmp_path / "casrl-data").mkdir()  # the store `casrl up` opens in its working directory
    store = Database.from_url(f"sqlite:///{tmp_path / 'casrl-data' / 'casrl.db'}")
    migrate(store.engine)
    newer = import_export(store, tmp_path / "newer").experiment_id
    up = spawn_up(tmp_path, "--workers", "1", "--port", str(free_port()), "--resume", str(tmp_path / "older"))
    try:
        assert up.wait(timeout=90) == 1
    finally:
        out = reap(up)
    assert "refused" in out and f"{newer}, a newer experiment of that name" in out, out
    with store.read() as s:
        assert s.scalar(select(func.count()).select_from(Experiment)) == 2  # the two imports, no third
        assert set(s.scalars(select(Job.status))) == {"cancelled"}  # imported unfinished, and nothing queued since
    assert not (tmp_path / "casrl-data" / "logs" / "worker-1.log").exists()
