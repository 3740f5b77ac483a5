"""HITCHFIT_STORE_URL and HITCHFIT_STORE_ENDPOINT_URL: a path made absolute (workers elsewhere open
it too), a URL kept, unset the data directory; an unknown protocol a clear error."""

from __future__ import annotations

import pytest

from app.settings import Settings
from app.store import FsspecStore, LocalStore, StoreError, open_store


def test_store_url_defaults_to_the_data_directory_and_paths_become_absolute(tmp_path,
                                                                           monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert Settings(data_dir=tmp_path / "d").resolved_store_url == str(tmp_path / "d")
    assert Settings(store_url="shared/store").resolved_store_url == str(tmp_path / "shared/store")
    assert Settings(store_url="file:///srv/x").resolved_store_url == "/srv/x"
    assert Settings(store_url="s3://bucket/p").resolved_store_url == "s3://bucket/p"
    assert Settings(store_url="  ", store_endpoint_url="").store_url is None
    monkeypatch.setenv("HITCHFIT_STORE_URL", "s3://b/q")
    monkeypatch.setenv("HITCHFIT_STORE_ENDPOINT_URL", "http://127.0.0.1:9000")
    env = Settings()
    assert (env.store_url, env.store_endpoint_url) == ("s3://b/q", "http://127.0.0.1:9000")


def test_open_store_picks_the_kind(tmp_path):
    assert isinstance(open_store(tmp_path), LocalStore)
    assert isinstance(open_store(f"file://{tmp_path}"), LocalStore)
    pytest.importorskip("s3fs")
    store = open_store("s3://bucket/prefix", endpoint_url="http://127.0.0.1:9")
    assert isinstance(store, FsspecStore) and store.child("blobs").url == "s3://bucket/prefix/blobs"
    assert store.name("fits/x/report.md") == "s3://bucket/prefix/fits/x/report.md"
    with pytest.raises(StoreError, match="nosuchproto"):
        open_store("nosuchproto://bucket")
