"""The content-addressed blob store."""

from __future__ import annotations

import hashlib

import pytest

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
    assert list((tmp_path / "blobs" / "tmp").iterdir()) == []


def test_paths_only_from_digests(tmp_path):
    store = BlobStore(tmp_path)
    for bad in ("../../etc/passwd", "BR10060.csv", "A" * 64, ""):
        with pytest.raises(ValueError, match="sha256"):
            store.path(bad)


def test_sweep_removes_temporaries_and_unreferenced_blobs(tmp_path):
    store = BlobStore(tmp_path)
    keep, drop = store.put(b"keep"), store.put(b"drop")
    (tmp_path / "tmp" / "put-half-written").write_bytes(b"partial")
    removed = store.sweep({keep})
    assert drop in removed and "tmp/put-half-written" in removed
    assert list(store) == [keep]
    assert not store.exists(drop)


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
