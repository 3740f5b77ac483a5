"""The REST contract a generated client relies on: operation ids, declared bodies, the report."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from report_check import report_errors
from service_helpers import upload, wait_for_fit

from app.routers.fits import REPORT_EXAMPLE

DOCS = Path(__file__).resolve().parents[2] / "docs"

OPERATIONS = {
    ("post", "/runs"): "upload_run",
    ("get", "/runs"): "list_runs",
    ("get", "/runs/{run_id}"): "get_run",
    ("get", "/runs/{run_id}/data"): "get_run_data",
    ("delete", "/runs/{run_id}"): "delete_run",
    ("post", "/fits"): "create_fit",
    ("get", "/fits"): "list_fits",
    ("get", "/fits/{fit_id}"): "get_fit",
    ("delete", "/fits/{fit_id}"): "cancel_fit",
    ("get", "/fits/{fit_id}/report"): "get_fit_report",
    ("get", "/fits/{fit_id}/plots/{name}"): "get_fit_plot",
    ("post", "/analysis"): "create_analysis",
    ("get", "/analysis/{analysis_id}"): "get_analysis",
    ("get", "/analysis/{analysis_id}/plots/{name}"): "get_analysis_plot",
    ("get", "/models"): "list_models",
    ("get", "/health"): "get_health",
    ("get", "/schemas/report.json"): "get_report_schema",
    ("post", "/fits/{fit_id}/predictions"): "predict_runs",
    ("get", "/fits/{fit_id}/export"): "export_fit_model",
}

BINARY = {"type": "string", "format": "binary"}


@pytest.fixture
def openapi(client) -> dict:
    return client.get("/openapi.json").json()


def _operations(openapi: dict):
    for path, item in openapi["paths"].items():
        for method, op in item.items():
            yield method, path, op


def test_the_operation_ids(openapi):
    assert {(m, p): op["operationId"] for m, p, op in _operations(openapi)} == OPERATIONS
    bodies = [n for n in openapi["components"]["schemas"] if n.startswith("Body_")]
    assert bodies == ["Body_upload_run"]


def test_every_response_has_a_body_schema_and_every_error_is_a_problem(openapi):
    for method, path, op in _operations(openapi):
        assert "500" in op["responses"], f"{method} {path}"
        for status, response in op["responses"].items():
            content = response.get("content", {})
            if status == "204":
                assert content == {}
                continue
            assert content, f"{method} {path} {status} declares no body"
            for media, body in content.items():
                assert body.get("schema"), f"{method} {path} {status} {media} has no schema"
            if int(status) >= 400 and path != "/health":
                assert list(content) == ["application/problem+json"], f"{method} {path} {status}"


def test_plots_are_binary_and_report_formats_have_their_media_types(openapi):
    for path in ("/fits/{fit_id}/plots/{name}", "/analysis/{analysis_id}/plots/{name}"):
        content = openapi["paths"][path]["get"]["responses"]["200"]["content"]
        assert content == {"image/png": {"schema": BINARY}, "image/svg+xml": {"schema": BINARY}}
    report = openapi["paths"]["/fits/{fit_id}/report"]["get"]["responses"]["200"]["content"]
    assert list(report) == ["text/markdown", "text/html", "text/csv", "application/json"]
    assert report["application/json"]["schema"] == {"$ref": "#/components/schemas/FitReport"}
    assert all(report[m]["schema"] == {"type": "string"} for m in list(report)[:3])
    fit_out = openapi["components"]["schemas"]["FitOut"]["properties"]["report"]
    assert {"$ref": "#/components/schemas/FitReport"} in fit_out["anyOf"]
    lc = openapi["components"]["schemas"]["LoadCaseFit"]["properties"]
    assert lc["per_run"]["items"] == {"$ref": "#/components/schemas/PerRunMetrics"}
    assert lc["parameters"]["additionalProperties"]["anyOf"][0] == {"type": "number"}


def test_the_report_example_is_a_valid_report():
    assert report_errors(REPORT_EXAMPLE) == []


def test_the_report_schema_is_public_and_the_published_file(make_client):
    client = make_client(api_key="s3cret")
    r = client.get("/schemas/report.json")
    assert r.status_code == 200 and r.headers["content-type"] == "application/schema+json"
    assert r.json() == json.loads((DOCS / "report.schema.json").read_text(encoding="utf-8"))
    assert client.get("/fits").status_code == 401


def test_served_reports_carry_the_schema_version_and_validate(client, run_files):
    ids = [upload(client, run_files(f"BR20{v:03d}", 20000, v)).json()["id"] for v in (60, 80, 100)]
    r = client.post("/fits", json={"run_ids": ids, "compare": [], "cross_validate": False,
                                   "pso": {"particles": 10, "iterations": 10, "restarts": 1}})
    assert r.status_code == 202, r.text
    fit = wait_for_fit(client, r.json()["id"])  # validates both served forms
    assert fit["status"] == "succeeded", fit["error"]
    assert fit["report"]["schema_version"] == 1 and fit["report"]["load_transfer"]["runs"]
    served = client.get(f"/fits/{fit['id']}/report").json()
    assert served == fit["report"]  # one document: the stored report is report.json
