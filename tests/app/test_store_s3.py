"""The store on an S3-compatible bucket: a real moto server on 127.0.0.1, s3fs in between.

The whole path goes through it: runs uploaded through the API land in the bucket (nothing under
the data directory), a fit (by the local pool, and by a Dask cluster whose workers read the runs'
bytes from the bucket themselves) publishes its reports and plot data there, the reports and
plots read back; bytes changed in the bucket are refused naming the object (a kept plot is drawn
again instead); a deleted run's bytes leave the bucket; the sweep removes orphans.

Skips when moto or s3fs is missing, unless ``HITCHFIT_REQUIRE_S3=1`` (CI).
"""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import (
    free_port,
    postgres_schema_url,
    require_distributed,
    require_module,
    upload,
    wait_for_fit,
    write_synthetic,
)

from app.blobs import BlobStore, DamagedBlobError
from app.main import create_app
from app.settings import Settings
from app.store import FsspecStore, open_store

moto_server = require_module("moto.server", "moto[server] is not installed (pip install -e "
                             "'.[test]')", "HITCHFIT_REQUIRE_S3")
require_module("s3fs", "s3fs is not installed (pip install -e '.[s3]')", "HITCHFIT_REQUIRE_S3")

QUICK = {"model": "velocity", "compare": [], "cross_validate": False,
         "pso": {"particles": 8, "iterations": 10, "restarts": 1, "seed": 2}}

AWS_ENV = {"AWS_ACCESS_KEY_ID": "hitchfit-test", "AWS_SECRET_ACCESS_KEY": "hitchfit-test",
           "AWS_DEFAULT_REGION": "us-east-1"}


@pytest.fixture(scope="module")
def s3_endpoint():
    """A moto S3 server on loopback (credentials in this process's environment, where the
    workers it spawns find them)."""
    saved = {k: os.environ.get(k) for k in AWS_ENV}
    os.environ.update(AWS_ENV)
    server = moto_server.ThreadedMotoServer(ip_address="127.0.0.1", port=free_port(),
                                            verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@pytest.fixture
def bucket(s3_endpoint) -> str:
    """A fresh bucket's URL, with a prefix (the store need not be a bucket's root)."""
    name = f"hitchfit-{uuid.uuid4().hex[:12]}"
    store = FsspecStore(f"s3://{name}", endpoint_url=s3_endpoint)
    store.fs.mkdir(name)
    return f"s3://{name}/store"


def _objects(bucket: str, endpoint: str) -> dict[str, float]:
    return dict(open_store(bucket, endpoint_url=endpoint).list(""))


def test_blobs_on_s3_put_get_refuse_damage_delete_and_sweep(bucket, s3_endpoint):
    blobs = BlobStore(open_store(bucket, endpoint_url=s3_endpoint).child("blobs"))
    keep, drop = blobs.put(b"referenced bytes"), blobs.put(b"orphan bytes")
    assert keep == hashlib.sha256(b"referenced bytes").hexdigest()
    assert blobs.get(keep) == b"referenced bytes" and blobs.put(b"referenced bytes") == keep
    assert sorted(blobs) == sorted([keep, drop])
    assert f"blobs/{keep[:2]}/{keep}" in _objects(bucket, s3_endpoint)

    # Changed in the bucket behind the store's back: refused naming the object, repaired by a put.
    blobs.store.put(f"{keep[:2]}/{keep}", b"tampered")
    with pytest.raises(DamagedBlobError, match=f"{bucket}/blobs/{keep[:2]}/{keep}"):
        blobs.get(keep)
    blobs.put(b"referenced bytes")
    assert blobs.get(keep) == b"referenced bytes"

    # Young blobs are an upload in progress elsewhere: kept whatever references them.
    assert blobs.sweep(set, max_age_s=3600) == []
    assert blobs.sweep(lambda: {keep}, max_age_s=-1) == [drop]
    assert list(blobs) == [keep] and not blobs.exists(drop)
    blobs.delete(keep)
    blobs.delete(keep)  # idempotent
    with pytest.raises(FileNotFoundError):
        blobs.get(keep)


def _inputs(tmp_path: Path) -> list[list[tuple[str, bytes]]]:
    out = []
    for p in (10, 20):
        paths = write_synthetic(tmp_path / "inputs", f"BR{p:02d}060", p * 1000, 60, seed=p)
        out.append([(f.name, f.read_bytes()) for f in paths])
    return out


@pytest.fixture
def s3_client(bucket, s3_endpoint, tmp_path):
    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        values = dict(data_dir=tmp_path / "data",
                      database_url=f"sqlite:///{tmp_path / 'hitchfit.db'}", workers=1,
                      progress_interval_s=0.05, warm_workers=False, store_url=bucket,
                      store_endpoint_url=s3_endpoint)
        values.update(overrides)
        c = TestClient(create_app(Settings(**values)))
        c.__enter__()
        opened.append(c)
        return c

    yield make
    for c in reversed(opened):
        c.__exit__(None, None, None)


def _fit_through_the_api(client, tmp_path: Path) -> tuple[list[str], dict]:
    run_ids = [upload(client, files).json()["id"] for files in _inputs(tmp_path)]
    resp = client.post("/fits", json={"run_ids": run_ids, **QUICK})
    assert resp.status_code == 202, resp.text
    fit = wait_for_fit(client, resp.json()["id"])
    assert fit["status"] == "succeeded", fit
    return run_ids, fit


def _problem(resp, status: int) -> dict:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"] == "application/problem+json"
    return resp.json()


def test_upload_fit_report_plots_and_damage_through_the_api_on_s3(s3_client, bucket,
                                                                   s3_endpoint, tmp_path):
    client = s3_client()
    storage = client.get("/health").json()["storage"]
    assert storage["ok"] and storage["store"] == {"path": bucket, "writable": True,
                                                  "free_bytes": None, "error": None}
    run_ids, fit = _fit_through_the_api(client, tmp_path)
    objects = _objects(bucket, s3_endpoint)
    fit_id = fit["id"]
    for name in ("report.json", "report.md", "report.html", "runs.csv", "plot-data.npz"):
        assert f"fits/{fit_id}/{name}" in objects
    assert sum(k.startswith("blobs/") for k in objects) == 2
    # Nothing of it in the data directory (only the SQLite database is there).
    data = tmp_path / "data"
    assert not [p for p in data.rglob("*") if p.is_file() and p.parent.name in ("blobs", "fits")
                or "fits" in p.relative_to(data).parts or "blobs" in p.relative_to(data).parts]
    assert [lc["executor"]["backend"] for lc in fit["report"]["load_cases"]] == ["local"] * 2

    md = client.get(f"/fits/{fit_id}/report", params={"format": "md"})
    assert md.status_code == 200 and md.text.startswith("# hitchfit report")
    png = client.get(f"/fits/{fit_id}/plots/coefficients.png")
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    assert f"fits/{fit_id}/plots/coefficients.png" in _objects(bucket, s3_endpoint)
    again = client.get(f"/fits/{fit_id}/plots/coefficients.png")
    assert again.content == png.content and "Server-Timing" not in again.headers  # kept

    store = open_store(bucket, endpoint_url=s3_endpoint)
    # A report changed in the bucket: refused, naming the object, never served.
    store.put(f"fits/{fit_id}/report.md", b"# not what the fit wrote\n")
    problem = _problem(client.get(f"/fits/{fit_id}/report", params={"format": "md"}), 409)
    assert f"{bucket}/fits/{fit_id}/report.md" in problem["detail"]
    assert problem["object"] == f"{bucket}/fits/{fit_id}/report.md"
    assert "not what the fit wrote" not in problem["detail"]
    # A kept plot changed there is drawn again from the (checked) plot data: the same bytes.
    store.put(f"fits/{fit_id}/plots/coefficients.png", b"\x89PNG tampered")
    redrawn = client.get(f"/fits/{fit_id}/plots/coefficients.png")
    assert redrawn.status_code == 200 and redrawn.content == png.content
    # Damaged plot data: no plot can be drawn from it, and the answer says which object.
    store.put(f"fits/{fit_id}/plot-data.npz", b"not the plot data")
    problem = _problem(client.get(f"/fits/{fit_id}/plots/fit_BR20060.png"), 409)
    assert f"fits/{fit_id}/plot-data.npz" in problem["detail"]

    # A run's bytes changed in the bucket: its data is refused naming the object.
    run = client.get(f"/runs/{run_ids[0]}").json()
    sha = run["files"][0]["sha256"]
    store.put(f"blobs/{sha[:2]}/{sha}", b"Time,Vx\n0,1\n")
    problem = _problem(client.get(f"/runs/{run_ids[0]}/data"), 409)
    assert f"{bucket}/blobs/{sha[:2]}/{sha}" in problem["detail"] and problem["file"]
    # A fit of it fails saying so, instead of fitting other bytes.
    resp = client.post("/fits", json={"run_ids": run_ids, **QUICK})
    failed = wait_for_fit(client, resp.json()["id"])
    assert failed["status"] == "failed" and f"blobs/{sha[:2]}/{sha}" in failed["error"]

    # Deleting a run removes its bytes from the bucket (no other run has them).
    other = client.get(f"/runs/{run_ids[1]}").json()["files"][0]["sha256"]
    assert client.delete(f"/runs/{run_ids[1]}").status_code in (200, 204)
    assert f"blobs/{other[:2]}/{other}" not in _objects(bucket, s3_endpoint)


def test_orphan_fit_files_and_blobs_in_the_bucket_are_swept(s3_client, bucket, s3_endpoint,
                                                            tmp_path):
    store = open_store(bucket, endpoint_url=s3_endpoint)
    orphan_fit = "f" * 32
    store.put(f"fits/{orphan_fit}/report.json", b"{}")
    orphan_blob = BlobStore(store.child("blobs")).put(b"an upload that never got its row")
    client = s3_client(abandoned_after_s=3600)  # young: a neighbour's work in progress
    run_ids, fit = _fit_through_the_api(client, tmp_path)
    keys = _objects(bucket, s3_endpoint)
    assert f"fits/{orphan_fit}/report.json" in keys
    assert f"blobs/{orphan_blob[:2]}/{orphan_blob}" in keys
    client.__exit__(None, None, None)
    s3_client(abandoned_after_s=0.001)  # its start-up sweeps what is older than that
    keys = _objects(bucket, s3_endpoint)
    assert not [k for k in keys if k.startswith(f"fits/{orphan_fit}/")]
    assert f"blobs/{orphan_blob[:2]}/{orphan_blob}" not in keys
    assert f"fits/{fit['id']}/report.json" in keys  # its fit exists
    assert sum(k.startswith("blobs/") for k in keys) == 2  # the runs' bytes stay


@pytest.mark.slow
@pytest.mark.postgres
def test_a_dask_cluster_reads_the_runs_from_the_bucket(s3_client, bucket, s3_endpoint,
                                                       tmp_path):
    require_distributed()
    from distributed import Client, LocalCluster

    pg = postgres_schema_url("hitchfit_s3")
    url = next(pg)
    try:
        # The workers are spawned with this process's environment: the bucket's credentials.
        with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                          dashboard_address=None, host="127.0.0.1",
                          preload=["app.executors.dask"]) as cluster, Client(cluster) as dask:
            client = s3_client(database_url=url, dask_scheduler=cluster.scheduler_address,
                               lease_s=5.0, heartbeat_s=0.5)
            run_ids, fit = _fit_through_the_api(client, tmp_path)
            where = {lc["executor"]["backend"] for lc in fit["report"]["load_cases"]}
            assert where == {"dask"}
            workers = set(dask.scheduler_info(n_workers=-1)["workers"])
            assert {lc["executor"]["worker"] for lc in fit["report"]["load_cases"]} <= workers
            assert f"fits/{fit['id']}/report.json" in _objects(bucket, s3_endpoint)
            csv = client.get(f"/fits/{fit['id']}/report", params={"format": "csv"})
            assert csv.status_code == 200 and csv.text.startswith("payload_kg")
            # Tampered in the bucket: the workers refuse the bytes and the fit fails naming them.
            sha = client.get(f"/runs/{run_ids[0]}").json()["files"][0]["sha256"]
            open_store(bucket, endpoint_url=s3_endpoint).put(f"blobs/{sha[:2]}/{sha}", b"x,y\n")
            resp = client.post("/fits", json={"run_ids": run_ids, **QUICK})
            failed = wait_for_fit(client, resp.json()["id"])
            assert failed["status"] == "failed" and f"blobs/{sha[:2]}/{sha}" in failed["error"]
    finally:
        next(pg, None)
