"""``/analysis``: the load-transfer analysis answered directly, its plots addressable."""

from __future__ import annotations

from pathlib import Path

from service_helpers import upload

from app import scratch


def _runs(client, run_files):
    return [upload(client, run_files(f"BR20{s:03d}", 20000, s)).json()["id"] for s in (60, 80, 100)]


def test_analysis_json_md_and_plots(client, run_files, data_dir):
    ids = _runs(client, run_files)
    r = client.post("/analysis", json={"run_ids": ids})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["run_ids"] == ids
    names = [run["name"] for run in body["analysis"]["runs"]]
    assert names == ["BR20060", "BR20080", "BR20100"]
    assert body["plots"]
    for url in body["plots"]:
        assert url.startswith(f"/analysis/{body['id']}/plots/")
        p = client.get(url)
        assert p.status_code == 200
        assert p.content.startswith(b"\x89PNG") or b"<svg" in p.content[:2000]
    # The same request again is answered from disk with the same id.
    again = client.post("/analysis", json={"run_ids": ids})
    assert again.json() == body
    assert client.get(f"/analysis/{body['id']}").json() == body

    md = client.post("/analysis", json={"run_ids": ids}, params={"format": "md"})
    assert md.status_code == 200 and md.headers["content-type"].startswith("text/markdown")
    assert "BR20080" in md.text
    assert "](plots/" not in md.text  # links point at the API's plot URLs


def test_analysis_problems(client, run_files):
    r = client.post("/analysis", json={"run_ids": ["nope"]})
    assert r.status_code == 422 and "nope" in r.json()["detail"]
    assert client.post("/analysis", json={"run_ids": []}).status_code == 422
    assert client.get("/analysis/" + "0" * 32).status_code == 404
    assert client.get("/analysis/../../etc").status_code == 404
    ids = _runs(client, run_files)[:1]
    aid = client.post("/analysis", json={"run_ids": ids}).json()["id"]
    r = client.get(f"/analysis/{aid}/plots/nothing.png")
    assert r.status_code == 404 and r.headers["content-type"] == "application/problem+json"


def test_analysis_files_lost_from_the_data_dir_are_computed_again(client, run_files, data_dir):
    ids = _runs(client, run_files)[:2]
    body = client.post("/analysis", json={"run_ids": ids}).json()
    out = data_dir / "analyses" / body["id"]
    (out / "analysis.md").unlink()
    (out / "run_ids.json").write_text("{damaged")
    for params in ({}, {"format": "md"}):
        r = client.get(f"/analysis/{body['id']}", params=params)
        assert r.status_code == 404, r.text
        assert r.headers["content-type"] == "application/problem+json"
        assert "POST /analysis" in r.json()["detail"]
    again = client.post("/analysis", json={"run_ids": ids}, params={"format": "md"})
    assert again.status_code == 200 and "BR20060" in again.text
    assert client.get(f"/analysis/{body['id']}").json() == body


def test_a_half_written_analysis_is_swept_at_start_up(make_client, data_dir):
    # Its writer is gone from this host (no such pid): abandoned, however young.
    pid = int(Path("/proc/sys/kernel/pid_max").read_text()) - 1
    while Path(f"/proc/{pid}").exists():
        pid -= 1
    host = scratch.tag().split("@")[1]
    partial = data_dir / "analyses" / ("0" * 32 + f".partial-{pid}.1@{host}-456")
    (partial / "plots").mkdir(parents=True)
    (partial / "analysis.json").write_text("{")
    make_client()
    assert not partial.exists()
