"""``POST /fits/{id}/predictions`` and ``GET /fits/{id}/export`` through the app, with fits run
by its workers; on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io

import pytest
from service_helpers import LONG_FIT, upload, wait_for_fit

QUICK = {"pso": {"particles": 12, "iterations": 20, "restarts": 1, "seed": 3},
         "cross_validate": False, "compare": []}


def _upload(client, run_files, payload_kg, speed, **kw) -> str:
    name = f"BR{payload_kg // 1000:02d}{speed:03d}"
    r = upload(client, run_files(name, payload_kg, speed, seed=speed, **kw))
    assert r.status_code in (200, 201), r.text
    return r.json()["id"]


@pytest.fixture
def fitted(client, run_files):
    """(fit body, fitted run ids): velocity on 10 t and 20 t at two speeds."""
    ids = [_upload(client, run_files, p, s) for p in (10000, 20000) for s in (60, 100)]
    r = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert r.status_code == 202, r.text
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "succeeded", fit["error"]
    return fit, ids


@pytest.mark.slow
def test_predictions_of_fitted_and_new_runs(client, run_files, fitted):
    fit, ids = fitted
    new = _upload(client, run_files, 20000, 80)
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": [ids[0], new]})
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["model"] == "velocity" and doc["fitted_payloads_kg"] == [10000, 20000]
    first, second = doc["predictions"]
    assert first["run_id"] == ids[0] and first["fitted"] is True
    expected = fit["report"]["load_cases"][0]["per_run"][0]
    assert first["name"] == expected["name"] and first["metrics"] == expected
    assert second["run_id"] == new and second["fitted"] is False
    assert second["load_case_payload_kg"] == 20000 and second["metrics"]["nrmse_pct"] > 0
    series = second["series"]
    assert len(series["time_s"]) == second["n_samples"] == len(series["predicted_N"])
    assert series["residual_N"][5] == pytest.approx(series["predicted_N"][5]
                                                    - series["measured_N"][5])

    c = client.post(f"/fits/{fit['id']}/predictions", params={"format": "csv"},
                    json={"run_ids": [ids[0], new]})
    assert c.status_code == 200 and c.headers["content-type"].startswith("text/csv")
    rows = list(csv.DictReader(io.StringIO(c.text)))
    assert len(rows) == first["n_samples"] + second["n_samples"]
    assert rows[-1]["run_id"] == new and rows[-1]["run"] == "BR20080"
    assert float(rows[-1]["predicted_N"]) == series["predicted_N"][-1]


@pytest.mark.slow
def test_prediction_refusals_are_422_problems_naming_the_payloads_or_the_channel(
        client, run_files, fitted):
    fit, _ = fitted
    other = _upload(client, run_files, 30000, 80)
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": [other]})
    assert r.status_code == 422 and r.headers["content-type"] == "application/problem+json"
    body = r.json()
    assert body["type"].endswith("payload-not-fitted") and body["run_id"] == other
    assert body["fitted_payloads_kg"] == [10000, 20000]
    assert "10000 kg, 20000 kg" in body["detail"] and "30000 kg" in body["detail"]

    (name, data), = run_files("BR10080", 10000, 80)
    header, *rest = data.decode().splitlines()
    cols = header.split(",")
    drop = cols.index("Fz_H")
    lines = [",".join(c for i, c in enumerate(line.split(",")) if i != drop)
             for line in [header, *rest]]
    lacking = upload(client, [(name, ("\n".join(lines) + "\n").encode())]).json()["id"]
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": [lacking]})
    assert r.status_code == 422
    assert r.json()["type"].endswith("missing-channel") and "Fz_H" in r.json()["detail"]
    assert r.json()["roles"] == ["hitch_fz"] and r.json()["run_id"] == lacking

    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": ["nope"]})
    assert r.status_code == 422 and "nope" in r.json()["detail"]
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": []})
    assert r.status_code == 422 and "run_ids" in r.json()["detail"]


@pytest.mark.slow
def test_exports(client, fitted):
    fit, _ = fitted
    j = client.get(f"/fits/{fit['id']}/export")
    assert j.status_code == 200 and j.json()["model"] == "velocity"
    assert [lc["values"] for lc in j.json()["load_cases"]] == [
        lc["parameters"] for lc in fit["report"]["load_cases"]]
    m = client.get(f"/fits/{fit['id']}/export", params={"format": "matlab"})
    assert m.status_code == 200 and m.headers["content-type"].startswith("text/x-matlab")
    assert 'filename="hitchfit_velocity.m"' in m.headers["content-disposition"]
    assert m.text.startswith("function Fxh = hitchfit_velocity(v, a, x, Fzh, Sbr, m2)")
    c = client.get(f"/fits/{fit['id']}/export", params={"format": "csv"})
    assert c.status_code == 200 and len(c.text.strip().splitlines()) == 3


def test_bad_export_and_prediction_requests_are_problems(client, run_files):
    r = client.get("/fits/nope/export")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"
    assert "nope" in r.json()["detail"]
    r = client.post("/fits/nope/predictions", json={"run_ids": ["x"]})
    assert r.status_code == 404
    ids = [_upload(client, run_files, 10000, 60)]
    running = client.post("/fits", json={"run_ids": ids, **LONG_FIT}).json()["id"]
    wait_for_fit(client, running, statuses=("running",))
    r = client.get(f"/fits/{running}/export")
    assert r.status_code == 409 and "running" in r.json()["detail"]
    r = client.post(f"/fits/{running}/predictions", json={"run_ids": ids})
    assert r.status_code == 409 and r.json()["type"].endswith("not-ready")
    r = client.get(f"/fits/{running}/export", params={"format": "xml"})
    assert r.status_code == 422 and "format" in r.json()["detail"]
    r = client.post(f"/fits/{running}/predictions", json={"run_ids": ids, "extra": 1})
    assert r.status_code == 422 and "extra" in r.json()["detail"]
    assert client.delete(f"/fits/{running}").status_code == 202
    assert wait_for_fit(client, running, timeout_s=30)["status"] == "cancelled"
    r = client.get(f"/fits/{running}/export")
    assert r.status_code == 409 and "cancelled" in r.json()["detail"]


@pytest.mark.slow
def test_payload_model_linear_over_rest_predicts_a_payload_not_fitted(client, run_files):
    ids = [_upload(client, run_files, p, s) for p in (10000, 20000, 30000) for s in (60, 100)]
    r = client.post("/fits", json={"run_ids": ids, **QUICK, "payload_model": "linear"})
    assert r.status_code == 202, r.text
    assert r.json()["request"]["payload_model"] == "linear"
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "succeeded", fit["error"]
    across = fit["report"]["across_payload"]
    assert across["payloads_kg"] == [10000, 20000, 30000] and len(across["fit"]["runs"]) == 6
    new = _upload(client, run_files, 25000, 80)
    r = client.post(f"/fits/{fit['id']}/predictions", json={"run_ids": [new]})
    assert r.status_code == 200, r.text
    (pred,) = r.json()["predictions"]
    assert pred["predicted_by"] == "across-payload" and pred["load_case_payload_kg"] is None
    assert pred["metrics"]["nrmse_pct"] > 0
    e = client.get(f"/fits/{fit['id']}/export", params={"format": "csv"})
    assert e.status_code == 200 and e.text.splitlines()[-1].startswith("velocity,across-payload")


def test_a_bad_payload_model_is_a_422_naming_the_field(client, run_files):
    ids = [_upload(client, run_files, 10000, s) for s in (60, 100)]
    r = client.post("/fits", json={"run_ids": ids, **QUICK, "payload_model": "linear"})
    assert r.status_code == 422, r.text
    assert "at least two payloads" in r.json()["detail"]
    assert r.json()["field"] == "payload_model"
    r = client.post("/fits", json={"run_ids": ids, **QUICK, "payload_model": "cubic"})
    assert r.status_code == 422
