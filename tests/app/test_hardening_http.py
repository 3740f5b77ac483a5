"""What the service sends back to browsers and spreadsheets: formula-safe CSV, security headers,
safe download names, the full ``Allow`` list of a 405, and ``X-API-Key`` in the OpenAPI document
only when the server has a key."""

from __future__ import annotations

import csv
import io

import pytest
from service_helpers import upload, wait_for_fit

from model.csvsafe import neutralise

QUICK = {"pso": {"particles": 12, "iterations": 20, "restarts": 1, "seed": 3},
         "cross_validate": False, "compare": []}
EVIL = '=HYPERLINK("http://evil.example/x","click")'


@pytest.mark.parametrize("cell, expected", [
    ("=1+2", "'=1+2"), ("+1+2", "'+1+2"), ("-1+cmd|' /C calc'!A0", "'-1+cmd|' /C calc'!A0"),
    ("@SUM(A1)", "'@SUM(A1)"), ("\t=1", "'\t=1"), ("\r=1", "'\r=1"),
    ("BR20080", "BR20080"), ("-512.0", "-512.0"), ("+1e-05", "+1e-05"), ("-inf", "'-inf"),
    (-512.0, -512.0), (3, 3), (None, None), ("", ""),
])
def test_cells_that_start_like_a_formula_get_a_quote_and_numbers_do_not(cell, expected):
    assert neutralise(cell) == expected


def _with_channel(data: bytes, name: str) -> bytes:
    lines = data.decode().splitlines()
    return "\n".join([lines[0] + f",{name}"] + [line + ", 1" for line in lines[1:]]).encode() + b"\n"


def test_run_data_csv_neutralises_channel_names_and_keeps_numbers(client, run_files):
    (fname, data), = run_files("BR10060", 10000, 60)
    r = upload(client, [(fname, _with_channel(data, "@SUM(1)"))])
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    resp = client.get(f"/runs/{run_id}/data", params={"format": "csv",
                                                      "channels": "@SUM(1),hitch_fx_N"})
    assert resp.status_code == 200, resp.text
    rows = list(csv.reader(io.StringIO(resp.text)))
    assert rows[0] == ["time_s", "'@SUM(1)", "hitch_fx_N"]
    assert float(rows[1][2]) < 0 and rows[1][2].startswith("-")  # numbers keep their sign
    assert resp.headers["content-disposition"] == f'inline; filename="{run_id}.csv"'
    assert resp.headers["x-content-type-options"] == "nosniff"


def test_a_fit_report_is_safe_to_open(client, run_files):
    """runs.csv neutralises a run named like a formula; every report download names its file;
    the HTML report carries a policy without script."""
    ids = []
    for i, speed in enumerate((60, 80, 100)):
        r = upload(client, run_files(f"BR10{speed:03d}", 10000, speed, seed=speed),
                   name=EVIL if i == 0 else f"run{speed}")
        assert r.status_code == 201, r.text
        ids.append(r.json()["id"])
    fit = client.post("/fits", json={"run_ids": ids, **QUICK}).json()
    fit = wait_for_fit(client, fit["id"])
    assert fit["status"] == "succeeded", fit["error"]

    resp = client.get(f"/fits/{fit['id']}/report", params={"format": "csv"})
    rows = list(csv.DictReader(io.StringIO(resp.text)))
    assert sorted(r["run"] for r in rows) == sorted(["'" + EVIL, "run80", "run100"])
    assert all(float(r["payload_kg"]) == 10000.0 for r in rows)
    assert not any(v.startswith(("=", "@")) for r in rows for v in r.values())

    for fmt, fname in (("csv", "runs.csv"), ("md", "report.md"), ("html", "report.html"),
                       ("json", "report.json")):
        resp = client.get(f"/fits/{fit['id']}/report", params={"format": fmt})
        assert resp.status_code == 200
        assert resp.headers["content-disposition"] == \
            f'inline; filename="hitchfit-{fit["id"]}-{fname}"'
        assert resp.headers["x-content-type-options"] == "nosniff"
    html = client.get(f"/fits/{fit['id']}/report", params={"format": "html"})
    policy = html.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "script-src" not in policy
    assert "img-src 'self' data:" in policy
    plot = fit["links"]["plots"][0]
    resp = client.get(plot)
    assert resp.headers["content-disposition"] == \
        f'inline; filename="hitchfit-{fit["id"]}-{plot.rsplit("/", 1)[1]}"'
    assert resp.headers["x-content-type-options"] == "nosniff"


@pytest.mark.parametrize("path", ["/health", "/runs", "/no-such-route", "/openapi.json",
                                  "/docs-assets/swagger-ui.css"])
def test_every_response_says_nosniff(client, path):
    assert client.get(path).headers["x-content-type-options"] == "nosniff"


def test_an_oversize_upload_refusal_says_nosniff_too(make_client, run_files):
    client = make_client(max_upload_mb=0.001)
    r = upload(client, run_files())
    assert r.status_code == 413
    assert r.headers["x-content-type-options"] == "nosniff"


def test_docs_pages_have_a_policy_allowing_their_own_inline_script_only(client):
    import base64
    import hashlib
    import re

    page = client.get("/docs")
    policy = page.headers["content-security-policy"]
    scripts = re.findall(r"<script>(.*?)</script>", page.text, re.S)
    assert scripts  # Swagger UI starts from an inline script
    for body in scripts:
        digest = base64.b64encode(hashlib.sha256(body.encode()).digest()).decode()
        assert f"'sha256-{digest}'" in policy
    assert "script-src 'self' 'sha256-" in policy and "'unsafe-inline'" not in \
        policy.split("script-src", 1)[1].split(";", 1)[0]
    redoc = client.get("/redoc").headers["content-security-policy"]
    assert "script-src 'self'" in redoc and "worker-src 'self' blob:" in redoc


@pytest.mark.parametrize("method, path, allowed", [
    ("OPTIONS", "/runs", "GET, POST"),
    ("PUT", "/runs/4f1c0b2a", "GET, DELETE"),
    ("PATCH", "/fits", "GET, POST"),
    ("POST", "/health", "GET"),
])
def test_405_lists_every_method_of_the_path(client, method, path, allowed):
    r = client.request(method, path)
    assert r.status_code == 405
    assert r.headers["allow"] == allowed
    assert f"allowed: {allowed}" in r.json()["detail"]


def test_openapi_declares_the_api_key_only_when_the_server_has_one(make_client):
    plain = make_client()
    open_doc = plain.get("/openapi.json").json()
    assert "securitySchemes" not in open_doc.get("components", {})
    for item in open_doc["paths"].values():
        for op in item.values():
            assert "security" not in op and "401" not in op["responses"]
    assert "X-API-Key" not in open_doc["info"]["description"]

    make_client.close(plain)  # one server per SQLite database: stop it before the keyed one
    keyed = make_client(api_key="s3cret").get("/openapi.json",
                                               headers={"X-API-Key": "s3cret"}).json()
    schemes = keyed["components"]["securitySchemes"]
    assert [s["name"] for s in schemes.values()] == ["X-API-Key"]
    runs_get = keyed["paths"]["/runs"]["get"]
    assert runs_get["security"] == [{name: []} for name in schemes]
    assert "401" in runs_get["responses"]
    assert "/health" in keyed["paths"] and "security" not in keyed["paths"]["/health"]["get"]
    assert "X-API-Key" in keyed["info"]["description"]
