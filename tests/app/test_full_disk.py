"""A full disk under the database: POST /fits answers 503 saying nothing was queued (never a
202 for a fit that will not run), and works again once there is space. On a real small tmpfs
(mounting one needs root, as in CI; elsewhere the test skips saying why)."""

from __future__ import annotations

import errno
import os
import subprocess
from pathlib import Path

import pytest
from service_helpers import upload, wait_for_fit

QUICK = {"model": "velocity", "compare": [], "cross_validate": False,
         "pso": {"particles": 8, "iterations": 10, "restarts": 1, "seed": 4}}


@pytest.fixture
def small_disk(tmp_path: Path):
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (CI runs the tests as root)")
    mount = tmp_path / "small"
    mount.mkdir()
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=6m", "tmpfs", str(mount)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {done.stderr.strip()}")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def _fill(directory: Path) -> Path:
    filler = directory / "filler"
    with filler.open("wb") as fh:
        try:
            while True:
                fh.write(b"\0" * 65536)
                fh.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    return filler


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_post_fits_on_a_full_disk_is_a_503_and_works_again_with_space(make_client, run_files,
                                                                       small_disk):
    client = make_client(data_dir=small_disk / "data",
                         database_url=f"sqlite:///{small_disk / 'hitchfit.db'}")
    ids = [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80)]
    filler = _fill(small_disk)
    refused = [client.post("/fits", json={"run_ids": ids, **QUICK,
                                           "pso": {**QUICK["pso"], "seed": i}})
               for i in range(20)]
    statuses = {r.status_code for r in refused}
    assert 503 in statuses, [r.text for r in refused]
    bad = next(r for r in refused if r.status_code == 503)
    assert bad.headers["content-type"] == "application/problem+json"
    assert "could not be recorded" in bad.json()["detail"]
    assert "nothing was queued" in bad.json()["detail"]
    assert statuses <= {202, 503}  # never a 500
    filler.unlink()
    again = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert again.status_code == 202, again.text
    assert wait_for_fit(client, again.json()["id"])["status"] == "succeeded"
    for r in refused:
        if r.status_code == 202:  # recorded before the disk filled up: it runs
            assert wait_for_fit(client, r.json()["id"])["status"] == "succeeded"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_upload_on_a_full_disk_is_a_507_naming_the_data_directory(make_client, run_files,
                                                                  small_disk):
    data = small_disk / "data"
    client = make_client(data_dir=data, database_url=f"sqlite:///{small_disk / 'hitchfit.db'}")
    healthy = client.get("/health")
    assert healthy.status_code == 200 and healthy.json()["status"] == "ok", healthy.text
    assert healthy.json()["storage"]["data_dir"]["writable"] is True
    filler = _fill(small_disk)
    before = client.get("/runs").json()

    refused = upload(client, run_files("BR10060", 10000, 60))
    assert refused.status_code == 507, refused.text
    assert refused.headers["content-type"] == "application/problem+json"
    problem = refused.json()
    assert problem["type"].endswith("insufficient-storage")
    assert str(data / "blobs") in problem["detail"]
    assert "the disk is full" in problem["detail"] and "nothing was stored" in problem["detail"]
    assert problem["directory"] == str(data / "blobs")
    assert problem["free_bytes"] == 0
    assert client.get("/runs").json() == before  # nothing half-stored
    assert not [p for p in (data / "blobs").rglob("*") if p.is_file()]

    # Degraded, not dead: HTTP 200, so an orchestrator does not restart it for nothing.
    health = client.get("/health")
    assert health.status_code == 200, health.text
    body = health.json()
    assert body["status"] == "degraded"
    assert body["storage"]["ok"] is False
    assert body["storage"]["data_dir"]["writable"] is False
    assert body["storage"]["data_dir"]["free_bytes"] == 0
    assert "No space left on device" in body["storage"]["data_dir"]["error"]

    filler.unlink()
    again = upload(client, run_files("BR10060", 10000, 60))
    assert again.status_code == 201, again.text
    assert client.get("/health").json()["status"] == "ok"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_upload_on_a_read_only_disk_is_a_507_and_health_says_remount(make_client, run_files,
                                                                     small_disk):
    data = small_disk / "data"
    client = make_client(data_dir=data, database_url=f"sqlite:///{small_disk / 'hitchfit.db'}")
    assert upload(client, run_files("BR10060", 10000, 60)).status_code == 201
    # A read-only bind mount of the data directory over itself: what the server opens from now
    # on is read-only, while the files it holds open (SQLite's, its lock) keep the mount busy
    # for a plain remount.
    subprocess.run(["mount", "--bind", str(data), str(data)], check=True)
    subprocess.run(["mount", "-o", "remount,bind,ro", str(data)], check=True)
    try:
        refused = upload(client, run_files("BR10080", 10000, 80))
        assert refused.status_code == 507, refused.text
        assert "read-only" in refused.json()["detail"]
        assert "remount it read-write" in refused.json()["detail"]
        health = client.get("/health")
        assert health.status_code == 200 and health.json()["status"] == "degraded"
        assert "remount" in health.json()["storage"]["data_dir"]["error"]
    finally:
        subprocess.run(["umount", str(data)], check=True)
    assert upload(client, run_files("BR10080", 10000, 80)).status_code == 201
    assert client.get("/health").json()["status"] == "ok"


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_upload_with_the_sqlite_disk_full_is_a_507_naming_the_database(make_client, run_files,
                                                                       small_disk, tmp_path):
    data = tmp_path / "roomy-data"
    db = small_disk / "hitchfit.db"
    client = make_client(data_dir=data, database_url=f"sqlite:///{db}")
    filler = _fill(small_disk)
    refused = upload(client, run_files("BR10060", 10000, 60))
    assert refused.status_code == 507, refused.text
    assert f"the SQLite database {db}" in refused.json()["detail"]
    assert "its disk is full" in refused.json()["detail"]
    # The blobs written before the row was refused are gone again.
    assert not [p for p in (data / "blobs").rglob("*") if p.is_file() and p.parent.name != "tmp"]
    health = client.get("/health").json()
    assert health["status"] == "degraded"
    assert health["storage"]["data_dir"]["writable"] is True
    assert health["storage"]["database_dir"]["path"] == str(small_disk)
    assert health["storage"]["database_dir"]["writable"] is False
    filler.unlink()
    assert upload(client, run_files("BR10060", 10000, 60)).status_code == 201


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
def test_a_fit_whose_report_finds_the_disk_full_fails_saying_so(make_client, run_files,
                                                               small_disk, tmp_path):
    data = small_disk / "data"
    client = make_client(data_dir=data, database_url=f"sqlite:///{tmp_path / 'hitchfit.db'}")
    ids = [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80)]
    filler = _fill(small_disk)
    r = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert r.status_code == 202, r.text  # the database has room: the fit is recorded and runs
    fit = wait_for_fit(client, r.json()["id"])
    assert fit["status"] == "failed"
    assert "could not be written to" in fit["error"] and str(data / "fits") in fit["error"]
    assert "the disk is full" in fit["error"] and "start the fit again" in fit["error"]
    assert "bug" not in fit["error"]
    filler.unlink()
    again = client.post("/fits", json={"run_ids": ids, **QUICK})
    assert wait_for_fit(client, again.json()["id"])["status"] == "succeeded"
