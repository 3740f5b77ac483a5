"""The content-addressed blob store."""

from __future__ import annotations

import hashlib
import os
import time
from pathlib import Path

import pytest

from app import scratch
from app.blobs import BlobStore, DamagedBlobError


def test_put_names_blobs_by_sha256_and_dedupes(tmp_path):
    store = BlobStore(tmp_path / "blobs")
    data = b"Time,Vx\n0, 60\n"
    digest = store.put(data)
    assert digest == hashlib.sha256(data).hexdigest()
    assert store.path(digest) == tmp_path / "blobs" / digest[:2] / digest
    assert store.get(digest) == data
    assert store.put(data) == digest
    assert list(store) == [digest]
    assert [p for p in (tmp_path / "blobs").rglob("*") if ".partial-" in p.name] == []


def test_paths_only_from_digests(tmp_path):
    store = BlobStore(tmp_path)
    for bad in ("../../etc/passwd", "BR10060.csv", "A" * 64, ""):
        with pytest.raises(ValueError, match="sha256"):
            store.path(bad)


def _age(path, seconds: float) -> None:
    then = time.time() - seconds
    os.utime(path, (then, then))


def test_sweep_removes_only_what_is_provably_abandoned(tmp_path):
    store = BlobStore(tmp_path)
    keep, drop, young = store.put(b"keep"), store.put(b"drop"), store.put(b"young")
    for digest in (keep, drop):
        _age(store.path(digest), 7200)
    tmp = tmp_path / "tmp"  # where servers before app.store wrote their puts
    host = scratch.tag().split("@")[1]
    pid_max = int(Path("/proc/sys/kernel/pid_max").read_text())
    dead = next(p for p in range(pid_max - 1, 1, -1) if not Path(f"/proc/{p}").exists())
    (tmp / f"put-{dead}.7@{host}-abc").write_bytes(b"its writer is gone")
    (tmp / f"put-{scratch.tag()}-abc").write_bytes(b"being written by this process")
    (tmp / f"put-{dead}.7@another_host-abc").write_bytes(b"another host's: age only")
    (tmp / "put-old").write_bytes(b"no tag, old")
    _age(tmp / "put-old", 7200)
    asked = []

    def referenced():
        asked.append(True)
        return {keep}

    removed = store.sweep(referenced, max_age_s=3600)
    assert sorted(removed) == sorted([drop, f"tmp/put-{dead}.7@{host}-abc", "tmp/put-old"])
    assert set(store) == {keep, young} and asked == [True]
    assert sorted(p.name for p in tmp.iterdir()) == sorted(
        [f"put-{scratch.tag()}-abc", f"put-{dead}.7@another_host-abc"])


def test_putting_existing_bytes_again_makes_the_blob_young(tmp_path):
    # An upload of bytes an abandoned upload left must not lose them to a sweep before its row.
    store = BlobStore(tmp_path)
    digest = store.put(b"left by a crash")
    _age(store.path(digest), 7200)
    assert store.put(b"left by a crash") == digest
    assert store.sweep(set, max_age_s=3600) == []
    assert store.exists(digest)


def test_delete_is_idempotent(tmp_path):
    store = BlobStore(tmp_path)
    d = store.put(b"x")
    store.delete(d)
    store.delete(d)
    assert not store.exists(d)
    with pytest.raises(FileNotFoundError):
        store.get(d)


def test_a_damaged_blob_is_refused_on_read_and_repaired_by_a_put(tmp_path):
    store = BlobStore(tmp_path)
    d = store.put(b"the uploaded bytes")
    store.path(d).write_bytes(b"changed on disk")
    with pytest.raises(DamagedBlobError, match=d):
        store.get(d)
    assert store.put(b"the uploaded bytes") == d
    assert store.get(d) == b"the uploaded bytes"


def test_put_recreates_a_store_removed_under_it(tmp_path):
    import shutil

    store = BlobStore(tmp_path / "blobs")
    shutil.rmtree(tmp_path / "blobs")
    d = store.put(b"bytes")
    assert store.get(d) == b"bytes"
