"""Schemathesis against the OpenAPI schema: no 5xx, no response that breaks the schema."""

from __future__ import annotations

from pathlib import Path

import pytest
import schemathesis
from hypothesis import HealthCheck
from hypothesis import settings as hsettings
from schemathesis.checks import ignored_auth, positive_data_acceptance

from service.api.app import create_app
from svc_helpers import make_settings

KEY = "schema-key"


@pytest.fixture
def api_schema(tmp_path: Path, sqlite_url: str, redis_url: str):  # type: ignore[no-untyped-def]
    app = create_app(make_settings(tmp_path, sqlite_url, redis_url, api_keys=[KEY]))
    from fastapi.testclient import TestClient

    with TestClient(app):  # run the lifespan: migrations
        yield schemathesis.openapi.from_asgi("/openapi.json", app)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@hsettings(max_examples=25, deadline=None, derandomize=True, suppress_health_check=list(HealthCheck))
def test_api_conforms_to_its_schema(case: schemathesis.Case) -> None:
    case.headers = {**(case.headers or {}), "Authorization": f"Bearer {KEY}"}
    # positive_data_acceptance is left out: some bounds (jobs per experiment across envs x methods
    # x seeds, grid cells per environment, override keys of the library's config tree) are
    # checked beyond what JSON Schema can say, and answered with a 422 naming the field
    # ignored_auth is left out: this test always sends a valid key, and the 401 paths (no key,
    # a wrong Bearer key, a wrong X-API-Key) are asserted one by one in test_svc_api.py
    case.call_and_validate(excluded_checks=[positive_data_acceptance, ignored_auth])
