"""docker-compose.yml's structure (no Docker engine runs here) and its settings."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from service.core.settings import Settings
from service.core.artifacts import ArtifactStore

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def test_services_exist(compose: dict) -> None:
    assert {"redis", "postgres", "minio", "api", "worker"} <= set(compose["services"])


def test_worker_scales(compose: dict) -> None:
    worker = compose["services"]["worker"]
    assert "container_name" not in worker and "ports" not in worker  # `--scale worker=N` needs both absent
    assert worker["command"][0] == "worker"
    assert worker["stop_signal"] == "SIGTERM"


def test_api_and_worker_share_settings(compose: dict, monkeypatch: pytest.MonkeyPatch) -> None:
    api, worker = compose["services"]["api"]["environment"], compose["services"]["worker"]["environment"]
    assert api == worker
    assert api["REDIS_URL"].startswith("redis://redis:")
    assert api["DATABASE_URL"].startswith("postgresql+psycopg://") and "@postgres:" in api["DATABASE_URL"]
    assert api["ARTIFACT_URL"].startswith("s3://")
    for key, value in api.items():
        monkeypatch.setenv(key, "k1,k2" if key == "CASRL_API_KEYS" else str(value))
    s = Settings()
    assert s.resolved_database_url == api["DATABASE_URL"] and s.api_keys == ["k1", "k2"]
    assert s.artifact_options == {"endpoint_url": "http://minio:9000"}
    api_deps = compose["services"]["api"]["depends_on"]
    assert api_deps["postgres"]["condition"] == "service_healthy"


def test_the_s3_settings_open_an_s3_store() -> None:
    pytest.importorskip("s3fs")
    store = ArtifactStore("s3://casrl-artifacts/artifacts", endpoint_url="http://127.0.0.1:1")
    assert store.uri("jobs", "job_x") == "s3://casrl-artifacts/artifacts/jobs/job_x"


def test_dockerfile_runs_the_casrl_command() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert 'ENTRYPOINT ["casrl"]' in text and '".[s3]"' in text
