"""A zipped TruckSim ``Results`` folder uploaded to a real ``hitchfit serve`` in one request, and
a zip bomb refused there without storing anything."""

from __future__ import annotations

import pytest
from zip_helpers import generate_formats, results_zip

pytestmark = pytest.mark.e2e


def test_a_results_zip_over_http(start_server, tmp_path):
    generated = generate_formats(tmp_path / "generated")
    data, expected = results_zip(generated)
    server = start_server()
    with server.client() as client:
        r = client.post("/runs", files=[("files", ("Results.zip", data, "application/zip"))])
        assert r.status_code == 201, r.text
        assert sorted(x["member"] for x in r.json()["runs"]) == sorted(expected)
        assert r.headers["x-content-type-options"] == "nosniff"

        bomb, _ = results_zip(generated, extra=(("Results/bomb.csv", b"1," * (40 << 20)),))
        r = client.post("/runs", files=[("files", ("bomb.zip", bomb, "application/zip"))])
        assert r.status_code == 413, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["limit"] == "zip-compression-ratio"
        assert len(client.get("/runs").json()) == 9
