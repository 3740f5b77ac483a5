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
