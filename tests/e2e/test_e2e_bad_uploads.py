"""Bad uploads over real HTTP: a 4xx problem, and no run and no stray file left behind."""

from __future__ import annotations

import httpx
import pytest
from service_helpers import (
    CASE_NAMES,
    bad_cases,
    run_files_in,
    stray_files,
    upload,
    write_synthetic,
)

pytestmark = pytest.mark.e2e


@pytest.fixture
def run_files(tmp_path):
    return run_files_in(tmp_path)


def _nothing_stored(http: httpx.Client, server) -> None:
    assert http.get("/runs").json() == []
    assert stray_files(server.data_dir) == []


def test_every_bad_file_is_a_problem(shared_server, run_files, tmp_path):
    cases = bad_cases(run_files, tmp_path)
    with shared_server.client() as http:
        for name in CASE_NAMES:
            files, words = cases[name]
            r = upload(http, files)
            assert r.status_code == 422, (name, r.text)
            assert r.headers["content-type"] == "application/problem+json"
            for word in words:
                assert word.lower() in r.json()["detail"].lower(), (name, r.json()["detail"])
        _nothing_stored(http, shared_server)


def test_oversize_and_wrong_content_type(shared_server, tmp_path):
    paths = write_synthetic(tmp_path / "big", "BR10060", 10000, 60, duration_s=60.0, dt=0.01)
    big = [(p.name, p.read_bytes()) for p in paths]
    assert len(big[0][1]) > 0.05 * 1024 * 1024  # over the server's HITCHFIT_MAX_UPLOAD_MB
    with shared_server.client() as http:
        r = upload(http, big)
        assert r.status_code == 413
        assert r.headers["content-type"] == "application/problem+json"
        assert "HITCHFIT_MAX_UPLOAD_MB" in r.json()["detail"]
        r = http.post("/runs", content=big[0][1][:2000], headers={"content-type": "text/csv"})
        assert r.status_code == 415 and "multipart/form-data" in r.json()["detail"]
        r = http.post("/runs", json={"files": ["BR10060.csv"]})
        assert r.status_code == 415
        _nothing_stored(http, shared_server)
