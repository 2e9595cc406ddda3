"""Workers reuse a seed's pre-training across jobs: the second job starts from the first one's entry."""

from __future__ import annotations

from pathlib import Path

import pytest

from casrl.device import cpu_flags
from service.core import queries
from service.core.db import Database
from service.core.queue import JobQueue
from service.core.settings import Settings
from service.experiments.spec import ExperimentSpec
from service.experiments.submit import create_experiment
from svc_helpers import TINY, make_settings, start_worker, stop_process

pytestmark = pytest.mark.timeout(240)


def _run_experiment(settings: Settings, methods: list[str], **env: str) -> list:
    spec = ExperimentSpec.model_validate(
        {"name": "pre", "env": "cartpole", "methods": methods, "seeds": 1, "episodes": 2,
         "overrides": TINY, "resources": {"threads": 1}}
    )
    db = Database.from_url(settings.resolved_database_url)
    with db.write() as s:
        created = create_experiment(s, spec, settings)
    JobQueue.from_settings(settings).enqueue(created.deliveries)
    worker = start_worker(settings, "--burst", **env)  # one worker: the jobs run one after the other
    assert worker.wait(timeout=200) == 0, stop_process(worker)
    with db.read() as s:
        ids = [j.id for j in sorted(queries.job_states(s, created.experiment.id), key=lambda j: methods.index(j.method))]
        return [queries.get_job(s, i) for i in ids]


def test_the_second_variant_starts_from_the_first_ones_pretraining(tmp_path: Path, sqlite_url: str, redis_url: str) -> None:
    settings = make_settings(tmp_path, sqlite_url, redis_url)
    first, second = _run_experiment(settings, ["casrl", "casrl-no-prior"])
    assert first.status == second.status == "finished"
    a, b = first.summary, second.summary
    assert a["pretrain_cache_hit"] is False and b["pretrain_cache_hit"] is True
    assert b["pretrain_cache_key"] == a["pretrain_cache_key"]  # the row says which entry it started from
    assert a["host_cpu_flags"] == " ".join(cpu_flags())  # and which kind of host finished it
    assert (Path(settings.resolved_artifact_url) / "pretrain" / f"{a['pretrain_cache_key']}.pt").is_file()
    # switched off, a job pre-trains itself though an entry for it exists, and its row says so
    jobs = _run_experiment(settings, ["casrl-no-prioritized"], CASRL_PRETRAIN_CACHE="0")
    assert jobs[0].status == "finished" and jobs[0].summary["pretrain_cache_key"] is None
