"""A fit request refused by the engine's check reads as a problem naming the field, before
anything is queued; the stored options are what the worker fits."""

from __future__ import annotations

from service_helpers import upload, wait_for_fit

QUICK = {"compare": [], "cross_validate": False,
         "pso": {"particles": 8, "iterations": 10, "restarts": 1, "seed": 4}}


def _without_fz(run_files, speed: int) -> list[tuple[str, bytes]]:
    (name, data), = run_files(f"BR10{speed:03d}", 10000, speed)
    head, sep, rest = data.partition(b"\n")
    assert b"Fz_H" in head
    return [(name, head.replace(b"Fz_H", b"Fz_X") + sep + rest)]


def test_a_run_without_a_channel_the_model_needs(client, run_files):
    r = upload(client, _without_fz(run_files, 60))
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    r = client.post("/fits", json={"run_ids": [run_id], **QUICK})
    assert r.status_code == 422
    problem = r.json()
    assert problem["type"] == "urn:hitchfit:problem:missing-channel"
    assert problem["run_id"] == run_id and problem["roles"] == ["hitch_fz"]
    assert problem["field"] == "channels"
    assert "Fz_H" in problem["detail"] and "channel_map" in problem["detail"]
    assert client.get("/fits").json() == []
    # F_zh from the load transfer needs no F_zh channel: accepted, and it runs.
    r = client.post("/fits", json={"run_ids": [run_id], **QUICK,
                                   "model_options": {"fz_source": "load-transfer"}})
    assert r.status_code == 202, r.text
    body = wait_for_fit(client, r.json()["id"])
    assert body["status"] == "succeeded", body["error"]
    assert body["report"]["settings"]["model_options"] == {"fz_source": "load-transfer"}


def test_weights_by_run_id_reach_the_engine_by_name(client, run_files):
    ids = [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80)]
    r = client.post("/fits", json={"run_ids": ids, **QUICK, "weights": {ids[0]: 3.0}})
    assert r.status_code == 202, r.text
    body = wait_for_fit(client, r.json()["id"])
    assert body["status"] == "succeeded", body["error"]
    assert body["request"]["weights"] == {ids[0]: 3.0}  # echoed as sent
    assert body["report"]["settings"]["weights"] == {"BR10060": 3.0}  # fitted by name
    r = client.post("/fits", json={"run_ids": ids, **QUICK, "weights": {ids[0]: -1.0}})
    assert r.status_code == 422 and r.json()["field"] == "weights"
    assert "'BR10060'" in r.json()["detail"]
