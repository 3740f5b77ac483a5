"""``/fits`` through the app (TestClient): validation, idempotency, fits in worker processes,
cancellation, reports and plots; on SQLite and PostgreSQL."""

from __future__ import annotations

import re
import time
from urllib.parse import urljoin

import pytest
from service_helpers import LONG_FIT, upload, wait_for_fit

QUICK = {"pso": {"particles": 12, "iterations": 30, "restarts": 1, "seed": 3},
         "cross_validate": False, "compare": []}


def load_case(client, run_files, payload_kg=10000, speeds=(60, 80, 100)) -> list[str]:
    ids = []
    for speed in speeds:
        name = f"BR{payload_kg // 1000:02d}{speed:03d}"
        r = upload(client, run_files(name, payload_kg, speed, seed=speed))
        assert r.status_code in (200, 201), r.text
        ids.append(r.json()["id"])
    return ids


# -- validation: 422 naming what to change, nothing queued -------------------------------------

@pytest.mark.parametrize("patch, words", [
    ({"model": "quadratic"}, ["quadratic", "velocity", "legacy"]),
    ({"compare": ["cubic"]}, ["cubic"]),
    ({"bounds": {"A99": [0, 1]}}, ["A99", "A21"]),
    ({"fixed": {"Q": 1.0}}, ["Q", "O_ff"]),
    ({"bounds": {"A21": [5, 1]}}, ["A21", "low bound"]),
    ({"bounds": {"A21": [0, 1]}, "fixed": {"A21": 0.5}}, ["A21", "both"]),
    ({"fixed": {"A21": 0, "A22": 0, "A23": 0, "B24": 0, "C25": 0, "O_ff": 0}}, ["every parameter"]),
    ({"window": {"start_s": 5, "stop_s": 1}}, ["window"]),
    ({"weights": {"not-a-run": 2.0}}, ["not-a-run", "run id"]),
    ({"model_options": {"fz_source": "telepathy"}}, ["telepathy"]),
    ({"pso": {"particle": 10}}, ["pso.particle", "unknown field"]),
    ({"pso": {"particles": 1}}, ["particles"]),
    ({"run_ids": []}, ["run_ids"]),
])
def test_bad_requests_are_422_problems(client, run_files, patch, words):
    body = {"run_ids": load_case(client, run_files, speeds=(60,)), **patch}
    r = client.post("/fits", json=body)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    detail = r.json()["detail"]
    for word in words:
        assert word in detail, detail
    assert client.get("/fits").json() == []


def test_unknown_run_ids_are_named(client):
    r = client.post("/fits", json={"run_ids": ["abc", "def"]})
    assert r.status_code == 422
    assert "abc" in r.json()["detail"] and "def" in r.json()["detail"]
    assert r.json()["run_ids"] == ["abc", "def"]


def test_runs_without_payload_need_one_or_single_group(client, run_files):
    (name, data), = run_files("trial", 10000, 60)
    run_id = upload(client, [("trial.csv", data)]).json()["id"]
    r = client.post("/fits", json={"run_ids": [run_id]})
    assert r.status_code == 422
    assert "payload_kg" in r.json()["detail"] and "single_group" in r.json()["detail"]
    assert client.post("/fits", json={"run_ids": [run_id], "single_group": True, **QUICK}
                       ).status_code == 202


def test_two_runs_of_one_name_are_refused(client, run_files):
    files = run_files()
    a = upload(client, files).json()["id"]
    b = upload(client, files, payload_kg=20000).json()["id"]
    r = client.post("/fits", json={"run_ids": [a, b]})
    assert r.status_code == 422
    assert "BR10060" in r.json()["detail"] and "name" in r.json()["detail"]


@pytest.mark.parametrize("settings, pso, cap", [
    ({"max_fit_work": 1e5}, {"particles": 40, "iterations": 200, "restarts": 1},
     "HITCHFIT_MAX_FIT_WORK"),
    ({"max_particles": 50}, {"particles": 60}, "HITCHFIT_MAX_PARTICLES"),
    ({"max_iterations": 100}, {"iterations": 101}, "HITCHFIT_MAX_ITERATIONS"),
    ({"max_restarts": 2}, {"restarts": 3}, "HITCHFIT_MAX_RESTARTS"),
    ({"max_runs_per_fit": 2}, {}, "HITCHFIT_MAX_RUNS_PER_FIT"),
])
def test_request_caps_are_422_naming_the_cap(make_client, run_files, settings, pso, cap):
    client = make_client(**settings)
    r = client.post("/fits", json={"run_ids": load_case(client, run_files), "pso": pso})
    assert r.status_code == 422
    problem = r.json()
    assert cap in problem["detail"] and problem["cap"] == cap
    assert problem["requested"] > problem["limit"]


def test_a_huge_run_list_meets_the_cap_before_any_lookup(client):
    # ~700 kB of ids: under the body limit, over PostgreSQL's 65535 bind parameters.
    ids = [f"r{i}" for i in range(70000)]
    for path in ("/fits", "/analysis"):
        r = client.post(path, json={"run_ids": ids})
        assert r.status_code == 422, r.text[:300]
        problem = r.json()
        assert problem["cap"] == "HITCHFIT_MAX_RUNS_PER_FIT" and problem["requested"] == 70000
        assert "HITCHFIT_MAX_RUNS_PER_FIT" in problem["detail"]


def test_oversize_json_body_is_a_413(client):
    r = client.post("/fits", content=b'{"run_ids": ["' + b"x" * (2 * 1024 * 1024) + b'"]}',
                    headers={"content-type": "application/json"})
    assert r.status_code == 413
    assert r.headers["content-type"] == "application/problem+json"
    assert r.json()["limit"] == "json-body" and "KiB" in r.json()["detail"]


@pytest.mark.parametrize("path", ["/fits", "/analysis"])
def test_a_json_route_sent_another_content_type_is_a_415(client, path):
    r = client.post(path, data={"run_ids": "abc"})  # a form, as curl -d sends by default
    assert r.status_code == 415, r.text
    assert r.headers["content-type"] == "application/problem+json"
    assert "application/json" in r.json()["detail"]
    assert "application/x-www-form-urlencoded" in r.json()["detail"]
    r = client.post(path, content=b'{"run_ids": ["abc"]}')  # no content type at all
    assert r.status_code == 415 and "no content type" in r.json()["detail"]
    r = client.post(path, json={"run_ids": ["abc"]})
    assert r.status_code == 422 and "abc" in r.json()["detail"]
    assert client.get("/fits").json() == []


def test_malformed_json_is_a_422_problem(client):
    r = client.post("/fits", content=b"{run_ids: [", headers={"content-type": "application/json"})
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    assert "JSON" in r.json()["detail"]


# -- idempotency -------------------------------------------------------------------------------

def test_idempotency_key_returns_the_first_fit(client, run_files):
    ids = load_case(client, run_files)
    body = {"run_ids": ids, **QUICK}
    first = client.post("/fits", json=body, headers={"Idempotency-Key": "k-1"})
    again = client.post("/fits", json=body, headers={"Idempotency-Key": "k-1"})
    assert first.status_code == again.status_code == 202
    assert again.json()["id"] == first.json()["id"]
    assert again.headers["location"] == first.headers["location"]
    other = client.post("/fits", json={**body, "pso": {**QUICK["pso"], "seed": 4}},
                        headers={"Idempotency-Key": "k-1"})
    assert other.status_code == 422
    assert "Idempotency-Key" in other.json()["detail"]
    without = client.post("/fits", json=body)
    assert without.json()["id"] != first.json()["id"]
    assert len(client.get("/fits").json()) == 2


# -- fits in worker processes ------------------------------------------------------------------

@pytest.mark.slow
def test_fit_runs_in_a_worker_and_reports(client, run_files, data_dir):
    ids = load_case(client, run_files) + load_case(client, run_files, 20000)
    r = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert r.status_code == 202
    assert r.headers["location"] == f"/fits/{r.json()['id']}"
    assert r.json()["status"] in ("queued", "running")
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "succeeded", fit["error"]
    assert fit["progress"] == 1.0 and fit["error"] is None
    assert fit["started_at"] and fit["finished_at"] >= fit["started_at"]
    report = fit["report"]
    assert [lc["payload_kg"] for lc in report["load_cases"]] == [10000, 20000]
    costs = [lc["cost_rms_N"] for lc in report["load_cases"]]
    # The job's cost pools both load cases (equal sample counts here).
    assert fit["best_cost_rms_N"] == pytest.approx((sum(c * c for c in costs) / 2) ** 0.5)
    for lc in report["load_cases"]:
        assert set(lc["parameters"]) == {"A21", "A22", "A23", "B24", "C25", "O_ff"}
        assert len(lc["per_run"]) == 3

    fit_id = fit["id"]
    j = client.get(f"/fits/{fit_id}/report")
    assert j.status_code == 200 and j.json()["load_cases"][0]["cost_rms_N"] == costs[0]
    # One document: the fit's stored report is report.json, load-transfer analysis included.
    assert j.json() == report and "load_transfer" in report
    for fmt, media, marker in (("md", "text/markdown", "|"), ("html", "text/html", "<"),
                               ("csv", "text/csv", ",")):
        resp = client.get(f"/fits/{fit_id}/report", params={"format": fmt})
        assert resp.status_code == 200, fmt
        assert resp.headers["content-type"].startswith(media)
        assert marker in resp.text
    # No plot is drawn when the fit succeeds: each is drawn from plot-data.npz when asked for.
    assert (data_dir / "fits" / fit_id / "plot-data.npz").is_file()
    assert not (data_dir / "fits" / fit_id / "plots").exists()
    # The HTML report's relative image links resolve to the fit's plot routes.
    html = client.get(f"/fits/{fit_id}/report", params={"format": "html"}).text
    sources = re.findall(r'src="([^"]+)"', html)
    assert sources
    for src in sources:
        resp = client.get(urljoin(f"/fits/{fit_id}/report", src))
        assert resp.status_code == 200, src
        assert resp.headers["server-timing"].startswith("draw;dur=")  # drawn by this request
    assert fit["links"]["plots"]
    for url in fit["links"]["plots"]:
        resp = client.get(url)
        assert resp.status_code == 200
        # the PNGs the report showed come from the cache; the SVGs are drawn now
        assert ("server-timing" in resp.headers) == url.endswith(".svg")
        if url.endswith(".png"):
            assert resp.content.startswith(b"\x89PNG") and resp.headers["content-type"] == "image/png"
        else:
            assert b"<svg" in resp.content[:2000]
    missing = client.get(f"/fits/{fit_id}/plots/nope.png")
    assert missing.status_code == 404
    assert fit["links"]["plots"][0].rsplit("/", 1)[-1] in missing.json()["detail"]
    assert client.get(f"/fits/{fit_id}/plots/..%2F..%2Freport.json").status_code == 404
    listed = client.get("/fits", params={"status": "succeeded"}).json()
    assert [f["id"] for f in listed] == [fit_id] and listed[0]["report"] is None
    r = client.delete(f"/fits/{fit_id}")
    assert r.status_code == 409 and "succeeded" in r.json()["detail"]
    # A finished fit no longer holds its runs.
    assert client.delete(f"/runs/{ids[0]}").status_code == 204
    assert client.get(f"/fits/{fit_id}/report").status_code == 200


@pytest.mark.slow
@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)  # about workers, not the DB
def test_same_seed_same_result(client, run_files):
    ids = load_case(client, run_files, speeds=(60, 100))
    a = client.post("/fits", json={"run_ids": ids, **QUICK}).json()["id"]
    b = client.post("/fits", json={"run_ids": ids, **QUICK}).json()["id"]
    fa, fb = wait_for_fit(client, a), wait_for_fit(client, b)
    assert fa["status"] == fb["status"] == "succeeded"
    la, lb = fa["report"]["load_cases"][0], fb["report"]["load_cases"][0]
    assert la["cost_rms_N"] == lb["cost_rms_N"]
    assert la["parameters"] == lb["parameters"]
    assert la["pso"]["history"] == lb["pso"]["history"]


def test_cancel_a_running_and_a_queued_fit(client, run_files):
    ids = load_case(client, run_files)
    running = client.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
    queued = client.post("/fits", json={"run_ids": ids, **QUICK}).json()["id"]
    body = wait_for_fit(client, running, statuses=("running",))
    # Progress reaches the row while the swarm works.
    deadline = time.monotonic() + 60
    while body["progress_detail"] is None and time.monotonic() < deadline:
        time.sleep(0.1)
        body = client.get(f"/fits/{running}").json()
    assert body["progress_detail"]["model"] == "lagged"
    assert body["best_cost_rms_N"] is not None

    # One worker: the second fit waits queued, and its runs cannot be deleted meanwhile.
    assert client.get(f"/fits/{queued}").json()["status"] == "queued"
    r = client.delete(f"/runs/{ids[0]}")
    assert r.status_code == 409 and running in r.json()["detail"]
    assert client.get(f"/fits/{running}/report").status_code == 409

    r = client.delete(f"/fits/{queued}")
    assert r.status_code == 200 and r.json()["status"] == "cancelled"
    r = client.delete(f"/fits/{running}")
    assert r.status_code == 202 and r.json()["cancel_requested"] is True
    t0 = time.monotonic()
    done = wait_for_fit(client, running, timeout_s=30)
    assert done["status"] == "cancelled", done
    assert time.monotonic() - t0 < 15
    assert client.get(f"/fits/{queued}").json()["status"] == "cancelled"
    r = client.get(f"/fits/{running}/report")
    assert r.status_code == 409 and "cancelled" in r.json()["detail"]
    assert client.delete(f"/fits/{running}").status_code == 200
    assert client.delete(f"/runs/{ids[0]}").status_code == 204


def test_unknown_fit_is_a_404(client):
    for path in ("/fits/nope", "/fits/nope/report", "/fits/nope/plots/a.png"):
        r = client.get(path)
        assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert client.delete("/fits/nope").status_code == 404
