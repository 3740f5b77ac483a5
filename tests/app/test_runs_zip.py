"""``POST /runs`` with one ``.zip``: a TruckSim ``Results`` folder in one request, and zips that are
refused as a whole (a bomb, a traversal member, over the size limit) storing nothing."""

from __future__ import annotations

import os
import zipfile

import pytest
from service_helpers import stray_files, upload, wait_for_fit
from zip_helpers import generate_formats, results_zip, zip_of

QUICK = {"pso": {"particles": 12, "iterations": 20, "restarts": 1, "seed": 3},
         "cross_validate": False, "compare": []}


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    return generate_formats(tmp_path_factory.mktemp("generated"))


def send_zip(client, data: bytes, filename: str = "Results.zip", **form):
    return upload(client, [(filename, data)], **form)


def assert_nothing_stored(client, data_dir):
    assert client.get("/runs").json() == []
    assert stray_files(data_dir) == []


def test_a_results_folder_stores_every_run_and_fits(client, generated):
    data, expected = results_zip(generated)
    r = send_zip(client, data)
    assert r.status_code == 201, r.text
    body = r.json()
    assert sorted(run["member"] for run in body["runs"]) == sorted(expected)
    for run in body["runs"]:
        payload, speed, thesis = expected[run["member"]]
        assert (run["payload_kg"], run["speed_kmh"]) == (payload, speed)  # from the manifest
        assert run["created"] is True
        folder = run["member"].split("/")[1]
        # ERD and VS carry their title; a CSV has none, so its folder names it
        assert run["name"] == folder if run["member"].endswith(".csv") else \
            run["name"].startswith(thesis)
        assert client.get(f"/runs/{run['id']}").json()["name"] == run["name"]
    skipped = {s["member"]: s["reason"] for s in body["skipped"]}
    assert len(skipped) == 10 and "not a run" in skipped["Results/picture.png"]
    assert sum(m.endswith(".par") for m in skipped) == 9
    assert len(client.get("/runs").json()) == 9

    again = send_zip(client, data)  # the same zip: the runs come back as they are
    assert again.status_code == 200
    assert [(x["id"], x["created"]) for x in again.json()["runs"]] == \
        [(x["id"], False) for x in body["runs"]]
    assert len(client.get("/runs").json()) == 9

    fit = client.post("/fits", json={"run_ids": [x["id"] for x in body["runs"]], **QUICK})
    assert fit.status_code == 202, fit.text
    done = wait_for_fit(client, fit.json()["id"])
    assert done["status"] == "succeeded", done["error"]
    assert [lc["payload_kg"] for lc in done["report"]["load_cases"]] == [10000, 20000, 30000]
    # the stored runs read back from their blobs as they were read from the zip
    data_csv = client.get(f"/runs/{body['runs'][3]['id']}/data", params={"format": "csv"})
    assert data_csv.status_code == 200 and data_csv.text.startswith("time_s,")


def test_form_fields_apply_to_every_run_of_the_zip(client, generated):
    data, _ = results_zip(generated, manifest=False)
    r = send_zip(client, data, payload_kg=12345, speed_kmh=70)
    assert r.status_code == 201, r.text
    assert {(x["payload_kg"], x["speed_kmh"]) for x in r.json()["runs"]} == {(12345.0, 70.0)}


def test_a_zip_bomb_is_a_413_naming_the_ratio_and_stores_nothing(client, data_dir, generated):
    data, _ = results_zip(generated, extra=(("Results/bomb.csv", b"0" * (64 << 20)),))
    assert len(data) < 1 << 20
    r = send_zip(client, data)
    assert r.status_code == 413, r.text
    problem = r.json()
    assert problem["type"] == "urn:hitchfit:problem:zip-limit"
    assert problem["limit"] == "zip-compression-ratio" and problem["found"] > 100
    assert "Results/bomb.csv" in problem["detail"] and "nothing was stored" in problem["detail"]
    assert_nothing_stored(client, data_dir)


def test_a_zip_over_the_unzipped_size_limit_is_a_413_naming_the_setting(make_client, data_dir,
                                                                         generated):
    client = make_client(max_unzipped_mb=1)
    data, _ = results_zip(generated, extra=(("Results/noise.bin", os.urandom(2 << 20)),))
    r = send_zip(client, data)
    assert r.status_code == 413, r.text
    problem = r.json()
    assert problem["limit"] == "HITCHFIT_MAX_UNZIPPED_MB"
    assert "HITCHFIT_MAX_UNZIPPED_MB" in problem["detail"] and "1.0 MiB" in problem["detail"]
    assert_nothing_stored(client, data_dir)


@pytest.mark.parametrize("member", ["../escape.csv", "/etc/cron.d/x.csv", "Results/../../x.csv"])
def test_a_traversal_member_is_a_422_and_stores_nothing(client, data_dir, generated, member):
    data, _ = results_zip(generated, extra=((member, b"Time,Vx\n0,1\n"),))
    r = send_zip(client, data)
    assert r.status_code == 422, r.text
    problem = r.json()
    assert problem["type"] == "urn:hitchfit:problem:unsafe-zip"
    assert member in problem["detail"] and "nothing in the zip was read" in problem["detail"]
    assert_nothing_stored(client, data_dir)


def test_a_link_member_is_a_422(client, data_dir, generated):
    data, _ = results_zip(generated)
    info = zipfile.ZipInfo("Results/link.csv")
    info.external_attr = (0o120777 << 16)
    import io

    buf = io.BytesIO(data)
    with zipfile.ZipFile(buf, "a") as zf:
        zf.writestr(info, "/etc/passwd")
    r = send_zip(client, buf.getvalue())
    assert r.status_code == 422 and "symbolic link" in r.json()["detail"]
    assert_nothing_stored(client, data_dir)


def test_a_zip_inside_the_zip_is_skipped_while_the_rest_is_stored(client, generated):
    inner, _ = results_zip(generated)
    csv_run = (generated["csv"] / "BR10080.csv").read_bytes()
    data = zip_of({"batch/inner.zip": inner, "batch/BR10080.csv": csv_run})
    r = send_zip(client, data)
    assert r.status_code == 201, r.text
    body = r.json()
    assert [(x["member"], x["name"], x["payload_kg"]) for x in body["runs"]] == \
        [("batch/BR10080.csv", "batch", 10000.0)]
    assert body["skipped"] == [{"member": "batch/inner.zip", "reason": "a zip inside the zip is "
                                "not opened: zip the run files themselves"}]


def test_a_zip_without_runs_is_a_422_listing_what_it_skipped(client, data_dir):
    r = send_zip(client, zip_of({"notes.txt": b"nothing here\n", "a.par": b"PARSFILE\nEND\n"}))
    assert r.status_code == 422, r.text
    problem = r.json()
    assert "no run in Results.zip" in problem["detail"]
    assert sorted(s["member"] for s in problem["skipped"]) == ["a.par", "notes.txt"]
    assert_nothing_stored(client, data_dir)


def test_a_zip_goes_alone_and_without_a_name(client, generated, run_files):
    data, _ = results_zip(generated)
    r = upload(client, [("Results.zip", data), *run_files()])
    assert r.status_code == 422 and "a .zip is uploaded alone" in r.json()["detail"]
    r = send_zip(client, data, name="mine")
    assert r.status_code == 422 and "a name cannot be given with a .zip" in r.json()["detail"]
    assert client.get("/runs").json() == []


def test_a_damaged_zip_is_a_422_naming_it(client, data_dir, generated):
    data, _ = results_zip(generated)
    r = send_zip(client, data[: len(data) // 2])
    assert r.status_code == 422, r.text
    assert r.json()["detail"].startswith("Results.zip")
    assert_nothing_stored(client, data_dir)


def test_the_zip_route_is_documented(client):
    op = client.get("/openapi.json").json()["paths"]["/runs"]["post"]
    assert ".zip" in op["description"] and "HITCHFIT_MAX_UNZIPPED_MB" in op["description"]
    schema = op["responses"]["201"]["content"]["application/json"]["schema"]
    refs = {s.get("$ref", "").rsplit("/", 1)[-1] for s in schema.get("anyOf", [])}
    assert {"RunOut", "ZipUploadOut"} <= refs
