"""The live server's OpenAPI document: valid, and schemathesis finds no server error."""

from __future__ import annotations

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from openapi_spec_validator import validate

pytestmark = pytest.mark.e2e


def test_openapi_document_validates(shared_server):
    doc = httpx.get(f"{shared_server.url}/openapi.json", timeout=30).json()
    validate(doc)
    assert {"/runs", "/fits", "/fits/{fit_id}", "/fits/{fit_id}/report", "/analysis", "/models",
            "/health"} <= set(doc["paths"])
    docs = httpx.get(f"{shared_server.url}/docs", timeout=30)
    assert docs.status_code == 200 and "swagger" in docs.text.lower()


def test_schemathesis_finds_no_server_error(shared_server):
    schema = schemathesis.openapi.from_url(f"{shared_server.url}/openapi.json")
    failures: list[str] = []

    @settings(max_examples=8, deadline=None, database=None,
              suppress_health_check=list(HealthCheck))
    def check(case):
        response = case.call(timeout=60)
        if response.status_code >= 500:
            failures.append(f"{case.method} {case.formatted_path}: {response.status_code} "
                            f"{response.text[:300]}")

    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 15
    for operation in operations:
        given(case=operation.as_strategy())(check)()
    assert failures == []
