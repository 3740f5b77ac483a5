"""``/runs`` through the app (TestClient), on SQLite and PostgreSQL."""

from __future__ import annotations

import csv
import io
import json
import os
import time

import pytest
from service_helpers import CASE_NAMES, bad_cases, stray_files, synthetic_run, upload

from model.formats import write_run
from model.run import RawRun

FORMATS = ["csv-native", "csv-converted", "erd", "vs32", "vs64", "mat"]
INSPECT_KEYS = ["name", "format", "n_samples", "duration_s", "sample_interval_s", "channels",
                "payload_kg", "speed_kmh", "brake_onset_s", "peak_decel_g", "hitch_fx_min_N",
                "hitch_fz_static_N"]


@pytest.mark.parametrize("fmt", FORMATS)
def test_upload_every_format(client, run_files, fmt):
    files = run_files("BR20080", 20000, 80, fmt)
    r = upload(client, files)
    assert r.status_code == 201, r.text
    body = r.json()
    assert r.headers["location"] == f"/runs/{body['id']}"
    for key in INSPECT_KEYS:
        assert key in body
    assert body["format"] == fmt
    assert body["name"] == "BR20080"
    assert body["payload_kg"] == 20000 and body["speed_kmh"] == 80
    assert body["n_samples"] == 160
    assert body["hitch_fx_min_N"] < 0
    assert [f["name"] for f in body["files"]] == [n for n, _ in files]
    assert len(body["sha256"]) == 64
    assert client.get(f"/runs/{body['id']}").json() == body


def test_same_bytes_again_return_the_existing_run(client, run_files, data_dir):
    files = run_files()
    first = upload(client, files)
    again = upload(client, files)
    assert first.status_code == 201 and again.status_code == 200
    assert again.json()["id"] == first.json()["id"]
    assert len(client.get("/runs").json()) == 1
    # Read differently (another payload), the same bytes are another run sharing the blob.
    other = upload(client, files, payload_kg=12000)
    assert other.status_code == 201 and other.json()["payload_kg"] == 12000
    assert other.json()["sha256"] == first.json()["sha256"]
    assert len(stray_files(data_dir)) == 1


def test_form_fields_set_payload_speed_name_and_channels(client, tmp_path):
    run = synthetic_run("x", 10000, 60)
    raw = run.raw
    # A user whose brake signal is PbkCh_L1 says so with channel_map.
    renamed = RawRun(source="mytest.csv", format=raw.format,
                     names=tuple("PbkCh_L1" if n == "Pbk_Con" else n for n in raw.names),
                     units=raw.units, data=raw.data, time_s=raw.time_s)
    path = write_run(renamed, tmp_path / "mytest.csv", "csv-native")[0]
    r = upload(client, [(path.name, path.read_bytes())], payload_kg=15000, speed_kmh=70,
               name="trial 7", channel_map=json.dumps({"brake": "PbkCh_L1"}))
    assert r.status_code == 201, r.text
    body = r.json()
    assert (body["name"], body["payload_kg"], body["speed_kmh"]) == ("trial 7", 15000, 70)
    assert body["channel_map"]["brake"] == "PbkCh_L1"
    assert body["brake_onset_s"] is not None


def test_list_filters_by_payload(client, run_files):
    for name, payload, speed in (("BR10060", 10000, 60), ("BR10080", 10000, 80),
                                 ("BR20060", 20000, 60)):
        assert upload(client, run_files(name, payload, speed)).status_code == 201
    assert [r["name"] for r in client.get("/runs").json()] == ["BR10060", "BR10080", "BR20060"]
    assert [r["name"] for r in client.get("/runs", params={"payload_kg": 10000}).json()] == [
        "BR10060", "BR10080"]
    assert client.get("/runs", params={"payload_kg": 30000}).json() == []
    assert len(client.get("/runs", params={"limit": 1, "offset": 1}).json()) == 1


def test_data_in_si_units_as_json_and_csv(client, run_files):
    run_id = upload(client, run_files("BR10060", 10000, 60)).json()["id"]
    r = client.get(f"/runs/{run_id}/data", params={"channels": "speed_mps,hitch_fx_N,Vx"})
    assert r.status_code == 200
    body = r.json()
    assert body["columns"] == ["time_s", "speed_mps", "hitch_fx_N", "Vx"]
    assert body["units"]["speed_mps"] == "m/s"
    # Vx is km/h in the file, m/s here: the same numbers as the canonical speed.
    assert body["data"]["speed_mps"][0] == pytest.approx(60 / 3.6)
    assert len(body["data"]["time_s"]) == body["n_samples"] == 160

    r = client.get(f"/runs/{run_id}/data", params={"channels": ["hitch_fx_N", "brake_MPa"],
                                                   "format": "csv"})
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/csv")
    rows = list(csv.reader(io.StringIO(r.text)))
    assert rows[0] == ["time_s", "hitch_fx_N", "brake_MPa"]
    assert len(rows) == 161
    assert float(rows[1][0]) == 0.0

    default = client.get(f"/runs/{run_id}/data").json()
    assert {"time_s", "speed_mps", "accel_mps2", "displacement_m", "hitch_fx_N", "hitch_fz_N",
            "brake_MPa"} <= set(default["columns"])


def test_unknown_channel_is_a_422_naming_the_closest(client, run_files):
    run_id = upload(client, run_files()).json()["id"]
    r = client.get(f"/runs/{run_id}/data", params={"channels": "Fx_HH"})
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    assert "Fx_HH" in r.json()["detail"] and "Fx_H" in r.json()["detail"]


def test_unknown_run_is_a_404_problem(client):
    for path in ("/runs/nope", "/runs/nope/data"):
        r = client.get(path)
        assert r.status_code == 404
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["status"] == 404 and "nope" in r.json()["detail"]
    assert client.delete("/runs/nope").status_code == 404


def test_delete_removes_the_run_and_its_bytes(client, run_files, data_dir):
    run_id = upload(client, run_files(fmt="erd")).json()["id"]
    assert len(stray_files(data_dir)) == 2
    r = client.delete(f"/runs/{run_id}")
    assert r.status_code == 204
    assert client.get(f"/runs/{run_id}").status_code == 404
    assert stray_files(data_dir) == []


def test_delete_keeps_bytes_another_run_shares(client, run_files, data_dir):
    files = run_files()
    a = upload(client, files).json()["id"]
    upload(client, files, payload_kg=11000)
    assert client.delete(f"/runs/{a}").status_code == 204
    assert len(stray_files(data_dir)) == 1


def test_delete_is_refused_while_an_active_fit_uses_the_run(client, run_files):
    from app.tables import FitRow, FitRunRow, utcnow

    run_id = upload(client, run_files()).json()["id"]
    factory = client.app.state.services.factory
    with factory() as session:
        # A row as another server instance running this fit would have left it.
        session.add(FitRow(id="f" * 32, status="running", request={}, run_ids=[run_id],
                           request_sha256="0" * 64, progress=0.3, cancel_requested=False,
                           created_at=utcnow()))
        session.flush()
        session.add(FitRunRow(fit_id="f" * 32, run_id=run_id))
        session.commit()
    r = client.delete(f"/runs/{run_id}")
    assert r.status_code == 409
    assert "f" * 32 in r.json()["detail"] and "running" in r.json()["detail"]
    with factory() as session:
        session.get(FitRow, "f" * 32).status = "succeeded"
        session.commit()
    assert client.delete(f"/runs/{run_id}").status_code == 204


def test_client_paths_in_file_names_are_only_names(client, run_files, data_dir, tmp_path):
    (name, data), = run_files()
    r = upload(client, [("../../../../tmp/evil/BR10060.csv", data)])
    assert r.status_code == 201
    assert r.json()["files"][0]["name"] == "BR10060.csv"
    assert not (tmp_path / "evil").exists()


# -- bad uploads: a problem naming the file and where, and nothing stored ----------------------

@pytest.mark.parametrize("case", CASE_NAMES)
def test_bad_upload_is_a_problem_and_stores_nothing(client, run_files, tmp_path, data_dir, case):
    files, words = bad_cases(run_files, tmp_path)[case]
    r = upload(client, files)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == 422 and problem["title"]
    for word in words:
        assert word.lower() in problem["detail"].lower(), problem["detail"]
    assert problem["file"]
    assert client.get("/runs").json() == []
    assert stray_files(data_dir) == []


def test_oversize_upload_is_a_413_naming_the_limit(make_client, run_files, data_dir):
    client = make_client(max_upload_mb=0.005)
    r = upload(client, run_files())  # ~25 kB
    assert r.status_code == 413
    assert r.headers["content-type"] == "application/problem+json"
    assert "HITCHFIT_MAX_UPLOAD_MB" in r.json()["detail"]
    assert r.json()["limit"] == "HITCHFIT_MAX_UPLOAD_MB" and r.json()["status"] == 413
    assert client.get("/runs").json() == []
    assert stray_files(data_dir) == []


def test_oversize_upload_without_content_length_is_cut_off(make_client, run_files, data_dir):
    client = make_client(max_upload_mb=0.005)
    (name, data), = run_files()
    boundary = "hitchfitboundary"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"files\"; filename=\"{name}\""
            f"\r\nContent-Type: text/csv\r\n\r\n").encode() + data + f"\r\n--{boundary}--\r\n".encode()

    def chunks():
        for i in range(0, len(body), 4096):
            yield body[i:i + 4096]

    r = client.post("/runs", content=chunks(),
                    headers={"content-type": f"multipart/form-data; boundary={boundary}"})
    assert r.status_code == 413
    assert stray_files(data_dir) == []


def test_wrong_content_type_is_a_415(client, run_files, data_dir):
    (name, data), = run_files()
    r = client.post("/runs", content=data, headers={"content-type": "text/csv"})
    assert r.status_code == 415
    assert r.headers["content-type"] == "application/problem+json"
    assert "multipart/form-data" in r.json()["detail"]
    r = client.post("/runs", json={"files": name})
    assert r.status_code == 415
    assert stray_files(data_dir) == []


def test_no_files_field_is_a_422(client):
    r = client.post("/runs", data={"payload_kg": "10000"},
                    files=[("other", ("x.csv", b"1", "text/csv"))])
    assert r.status_code == 422
    assert "files" in r.json()["detail"]


@pytest.mark.parametrize("value, words", [
    ("{not json", ["not valid JSON"]),
    ('["brake"]', ["JSON object"]),
    ('{"brakes": "PbkCh_L1"}', ["brakes", "role"]),
    ('{"brake": "NoSuchChannel"}', ["NoSuchChannel"]),
])
def test_bad_channel_map_is_a_422(client, run_files, data_dir, value, words):
    r = upload(client, run_files(), channel_map=value)
    assert r.status_code == 422, r.text
    for word in words:
        assert word in r.json()["detail"]
    assert stray_files(data_dir) == []


@pytest.mark.parametrize("field, value", [("payload_kg", "-5"), ("speed_kmh", "fast"),
                                          ("payload_kg", "inf")])
def test_bad_form_values_are_a_422_naming_the_field(client, run_files, field, value):
    r = upload(client, run_files(), **{field: value})
    assert r.status_code == 422
    assert field in r.json()["detail"]


def test_a_run_without_hitch_force_uploads_but_cannot_be_fitted(client, tmp_path):
    raw = synthetic_run("BR10060", 10000, 60).raw
    keep = [i for i, n in enumerate(raw.names) if n != "Fx_H"]
    carsim = RawRun(source="BR10060.csv", format=raw.format,
                    names=tuple(raw.names[i] for i in keep),
                    units=tuple(raw.units[i] for i in keep), data=raw.data[:, keep],
                    time_s=raw.time_s)
    path = write_run(carsim, tmp_path / "BR10060.csv", "csv-native")[0]
    r = upload(client, [(path.name, path.read_bytes())])
    assert r.status_code == 201
    assert r.json()["hitch_fx_min_N"] is None
    f = client.post("/fits", json={"run_ids": [r.json()["id"]]})
    assert f.status_code == 422
    assert "hitch_fx" in f.json()["detail"] and "channel_map" in f.json()["detail"]


def test_interrupted_upload_leaves_no_stray_file_after_restart(make_client, data_dir):
    from app.blobs import BlobStore

    # A crash between writing a blob and committing its row leaves an unreferenced blob and a
    # temporary file; the next start sweeps both once older than HITCHFIT_ABANDONED_AFTER_S
    # (younger ones may be a neighbour's upload in progress: they stay).
    store = BlobStore(data_dir / "blobs")
    orphan = store.put(b"orphan bytes")
    young = store.put(b"maybe a neighbour's upload")
    (data_dir / "blobs" / "tmp" / "put-xyz").write_bytes(b"half")
    two_hours_ago = time.time() - 7200
    for path in (store.path(orphan), data_dir / "blobs" / "tmp" / "put-xyz"):
        os.utime(path, (two_hours_ago, two_hours_ago))
    assert len(stray_files(data_dir)) == 3
    make_client(abandoned_after_s=3600)
    assert stray_files(data_dir) == [f"{young[:2]}/{young}"]


# -- stored bytes lost from the data directory: a 409 saying what to do, never a 500 ----------

@pytest.mark.parametrize("damage, word", [("deleted", "missing from"), ("overwritten", "damaged")])
def test_lost_stored_bytes_are_a_409_and_uploading_again_restores_them(client, run_files, data_dir,
                                                                       damage, word):
    files = run_files(fmt="erd")
    run = upload(client, files).json()
    bin_sha = run["files"][1]["sha256"]
    blob = data_dir / "blobs" / bin_sha[:2] / bin_sha
    if damage == "deleted":
        blob.unlink()
    else:
        blob.write_bytes(b"not the bytes that were uploaded")
    for method, path, kwargs in (("get", f"/runs/{run['id']}/data", {}),
                                 ("get", "/models", {"params": {"run_ids": [run["id"]]}}),
                                 ("post", "/analysis", {"json": {"run_ids": [run["id"]]}})):
        r = getattr(client, method)(path, **kwargs)
        assert r.status_code == 409, (path, r.text)
        assert r.headers["content-type"] == "application/problem+json"
        problem = r.json()
        assert problem["file"] == "BR10060.bin" and problem["run_id"] == run["id"]
        assert word in problem["detail"] and "upload BR10060.erd + BR10060.bin again" in \
            problem["detail"]
    again = upload(client, files)
    assert again.status_code == 200 and again.json()["id"] == run["id"]
    assert client.get(f"/runs/{run['id']}/data").status_code == 200


def test_uploads_work_after_the_blob_store_was_removed(client, run_files, data_dir):
    import shutil

    first = upload(client, run_files())
    shutil.rmtree(data_dir / "blobs")
    assert upload(client, run_files("BR10080", 10000, 80)).status_code == 201
    again = upload(client, run_files())
    assert again.status_code == 200 and again.json()["id"] == first.json()["id"]
    assert client.get(f"/runs/{first.json()['id']}/data").status_code == 200
