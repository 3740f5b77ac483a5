"""Cross-cutting API behaviour: the API key, problem details for framework errors, CORS, the
OpenAPI document."""

from __future__ import annotations

import pytest
from openapi_spec_validator import validate
from service_helpers import upload

PROTECTED = [("get", "/runs"), ("get", "/fits"), ("get", "/models"),
             ("post", "/analysis"), ("get", "/runs/x/data")]


def test_api_key_guards_everything_but_health_and_docs(make_client, run_files):
    client = make_client(api_key="s3cret")
    for method, path in PROTECTED:
        r = getattr(client, method)(path)
        assert r.status_code == 401, path
        assert r.headers["content-type"] == "application/problem+json"
        assert "X-API-Key" in r.json()["detail"]
    assert client.get("/runs", headers={"X-API-Key": "wrong"}).status_code == 401
    assert client.get("/runs", headers={"X-API-Key": "s3cret"}).status_code == 200
    r = upload(client, run_files())
    assert r.status_code == 401
    for path in ("/health", "/docs", "/openapi.json"):
        assert client.get(path).status_code == 200, path


def test_no_api_key_configured_means_open(client):
    assert client.get("/runs").status_code == 200


def test_framework_errors_are_problems(client):
    r = client.get("/no/such/route")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert "/docs" in r.json()["detail"]
    r = client.put("/runs")
    assert r.status_code == 405 and r.headers["content-type"] == "application/problem+json"
    r = client.get("/runs", params={"limit": "many"})
    assert r.status_code == 422
    problem = r.json()
    assert problem["errors"][0]["loc"] == "query.limit"
    assert "limit" in problem["detail"]


def test_cors_is_off_unless_configured(make_client):
    closed = make_client()
    r = closed.options("/runs", headers={"Origin": "https://app.example",
                                         "Access-Control-Request-Method": "GET"})
    assert "access-control-allow-origin" not in r.headers


def test_cors_allows_configured_origins(make_client, tmp_path):
    client = make_client(cors_origins=["https://app.example"], data_dir=tmp_path / "other")
    r = client.options("/runs", headers={"Origin": "https://app.example",
                                         "Access-Control-Request-Method": "GET"})
    assert r.headers["access-control-allow-origin"] == "https://app.example"


@pytest.fixture
def openapi(client) -> dict:
    return client.get("/openapi.json").json()


def test_openapi_document_validates(openapi):
    validate(openapi)


def test_every_route_documents_its_errors_as_problem_details(openapi):
    for path, item in openapi["paths"].items():
        for method, op in item.items():
            errors = {s: r for s, r in op["responses"].items() if s.isdigit() and int(s) >= 400}
            assert errors, f"{method} {path} documents no error response"
            for status, response in errors.items():
                content = response.get("content", {})
                if path == "/health":
                    continue
                assert "application/problem+json" in content, f"{method} {path} {status}"
                assert content["application/problem+json"]["schema"]["$ref"].endswith("/Problem")
                assert "example" in content["application/problem+json"]
            assert op.get("summary"), f"{method} {path} has no summary"
    assert "HTTPValidationError" not in openapi["components"]["schemas"]


def test_request_and_response_bodies_have_examples(openapi):
    schemas = openapi["components"]["schemas"]
    for name in ("FitRequest", "FitOut", "RunOut", "ModelInfo", "Health", "AnalysisRequest",
                 "AnalysisOut"):
        assert schemas[name].get("examples"), name


def test_every_operation_shows_an_example_of_its_body_and_answers(openapi):
    schemas = openapi["components"]["schemas"]

    def has_example(content: dict) -> bool:
        if "example" in content or "examples" in content:
            return True
        schema = content.get("schema", {})
        schema = schema.get("items", schema)
        ref = schema.get("$ref", "")
        return bool(ref) and bool(schemas[ref.rsplit("/", 1)[-1]].get("examples"))

    for path, item in openapi["paths"].items():
        for method, op in item.items():
            for media, content in op.get("requestBody", {}).get("content", {}).items():
                assert has_example(content), f"{method} {path} request {media}"
            for status, response in op["responses"].items():
                for media, content in response.get("content", {}).items():
                    if not media.startswith("image/"):  # a plot's bytes have no useful example
                        assert has_example(content), f"{method} {path} {status} {media}"


def test_the_api_key_guards_every_documented_route_but_health(make_client):
    # One app only: a second server on one SQLite database is refused.
    client = make_client(api_key="s3cret")
    openapi = client.get("/openapi.json").json()
    for path, item in openapi["paths"].items():
        url = path.format(run_id="x", fit_id="x", analysis_id="x", name="a.png")
        for method in item:
            r = client.request(method.upper(), url)
            if path in ("/health", "/schemas/report.json"):
                assert r.status_code == 200
            else:
                assert r.status_code == 401, f"{method} {path}: {r.status_code}"
                assert r.headers["content-type"] == "application/problem+json"
