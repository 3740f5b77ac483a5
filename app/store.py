"""Where the service's bytes live: a directory, or an S3-compatible bucket through fsspec.

``HITCHFIT_STORE_URL`` names the store: a path (default the data directory; a shared directory
such as NFS or a ReadWriteMany volume when several machines use it) or a URL such as
``s3://bucket/prefix`` (any fsspec protocol whose package is installed; S3 needs the ``[s3]``
extra, s3fs). Everything above this module sees *keys* (``blobs/ab/abcd...``,
``fits/<id>/report.json``) and whole objects:

- :meth:`Store.put` never shows a reader half an object: a directory writes a scratch file
  beside the target (its name says who writes it, :mod:`app.scratch`) and renames it into place;
  a bucket takes one whole-object PUT (S3 makes an object visible only once it is complete, a
  multipart upload included);
- :meth:`Store.get` returns the bytes or raises :class:`FileNotFoundError`; checking them against
  their sha256 is the caller's, who knows the digest (the database holds every digest);
- listings (:meth:`Store.list`) give each object's modification time, what the sweeps of
  abandoned bytes go by.

Credentials of a bucket are the standard ones of its library (for S3: ``AWS_ACCESS_KEY_ID``,
``AWS_SECRET_ACCESS_KEY``, ``AWS_SESSION_TOKEN``, ``AWS_PROFILE``, an instance role);
``HITCHFIT_STORE_ENDPOINT_URL`` points S3 at another S3-compatible server (MinIO, Ceph, a test
server). Nothing secret is part of the URL a server hands its cluster workers.
"""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

from app import scratch

__all__ = ["FsspecStore", "LocalStore", "Store", "StoreError", "is_url", "open_store", "probe"]

SCRATCH = ".partial-"
"""In the name of a local object being written (``<name>.partial-<writer's tag>-<random>``)."""


class StoreError(OSError):
    """The store cannot be reached or refused an operation (not a missing object)."""


def is_url(location: str | os.PathLike) -> bool:
    """Whether ``location`` is a URL (``s3://...``) rather than a path."""
    return "://" in str(location) and not str(location).startswith("file://")


class Store:
    """Objects under keys (``a/b/c``: slash-separated, no ``..``)."""

    url: str
    """Where the store is, for messages and for workers that open it again (no credentials)."""

    def put(self, key: str, data: bytes) -> None:
        raise NotImplementedError

    def get(self, key: str) -> bytes:
        raise NotImplementedError

    def exists(self, key: str) -> bool:
        raise NotImplementedError

    def delete(self, key: str) -> None:
        """Remove ``key`` (nothing if absent)."""
        raise NotImplementedError

    def delete_prefix(self, prefix: str) -> None:
        """Remove every object under ``prefix/``."""
        raise NotImplementedError

    def list(self, prefix: str) -> Iterator[tuple[str, float]]:
        """``(key, modification time in seconds since the epoch)`` of every object under
        ``prefix/`` (none while it is written: a scratch file is not an object)."""
        raise NotImplementedError

    def touch(self, key: str) -> None:
        """Make ``key`` young again (a sweep goes by age)."""
        raise NotImplementedError

    def local_path(self, key: str) -> Path | None:
        """The file of ``key`` when the store is a directory, else ``None``."""
        return None

    def name(self, key: str) -> str:
        """Where ``key`` is, for a message."""
        return f"{self.url.rstrip('/')}/{key}"

    def child(self, prefix: str) -> Store:
        """The store of the keys under ``prefix/``."""
        raise NotImplementedError


def _check_key(key: str) -> str:
    parts = key.split("/")
    if not key or any(p in ("", ".", "..") for p in parts):
        raise ValueError(f"not a store key: {key!r}")
    return key


class LocalStore(Store):
    """A directory (local disk, or one every machine mounts)."""

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        self.url = str(self.root)

    def _path(self, key: str) -> Path:
        return self.root / _check_key(key)

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def name(self, key: str) -> str:
        return str(self._path(key))

    def child(self, prefix: str) -> LocalStore:
        return LocalStore(self._path(prefix))

    def put(self, key: str, data: bytes) -> None:
        final = self._path(key)
        final.parent.mkdir(parents=True, exist_ok=True)
        # Unique per writer and call: two threads of one process may write one key at once.
        part = final.with_name(f"{final.name}{SCRATCH}{scratch.tag()}-{secrets.token_hex(4)}")
        try:
            with open(part, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(part, final)
        finally:
            part.unlink(missing_ok=True)

    def get(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).is_file()

    def delete(self, key: str) -> None:
        self._path(key).unlink(missing_ok=True)

    def delete_prefix(self, prefix: str) -> None:
        import shutil

        shutil.rmtree(self._path(prefix), ignore_errors=True)

    def list(self, prefix: str = "") -> Iterator[tuple[str, float]]:
        base = self._path(prefix) if prefix else self.root
        if not base.is_dir():
            return
        for dirpath, _dirs, files in os.walk(base):
            for f in sorted(files):
                if SCRATCH in f:
                    continue
                path = Path(dirpath) / f
                try:
                    mtime = path.stat().st_mtime
                except FileNotFoundError:
                    continue
                yield path.relative_to(self.root).as_posix(), mtime

    def touch(self, key: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            os.utime(self._path(key))

    def scratch_files(self, prefix: str = "") -> Iterator[Path]:
        """Files being written (or left half-written) under ``prefix``."""
        base = self._path(prefix) if prefix else self.root
        if not base.is_dir():
            return
        for dirpath, _dirs, files in os.walk(base):
            for f in files:
                if SCRATCH in f:
                    yield Path(dirpath) / f


class FsspecStore(Store):
    """A bucket (or any fsspec file system) at ``url``, e.g. ``s3://bucket/prefix``.

    Parameters
    ----------
    url
        ``protocol://bucket[/prefix]``.
    endpoint_url
        Another S3-compatible server than AWS (``HITCHFIT_STORE_ENDPOINT_URL``).
    options
        Further fsspec storage options (credentials come from the environment).
    """

    def __init__(self, url: str, *, endpoint_url: str | None = None, fs: Any = None,
                 **options: Any):
        self.url = url.rstrip("/")
        self.endpoint_url = endpoint_url
        protocol, _, path = self.url.partition("://")
        self._base = path.strip("/")
        if fs is None:
            try:
                import fsspec
            except ImportError:
                raise StoreError(f"HITCHFIT_STORE_URL={url} needs fsspec and the package of "
                                 f"its protocol {protocol!r}: pip install 'hitchfit[s3]'") from None
            opts = dict(options)
            if endpoint_url:
                opts.setdefault("client_kwargs", {})["endpoint_url"] = endpoint_url
            # Another server (replica, worker) changes the bucket: never answer from a listing
            # cached here.
            opts.setdefault("use_listings_cache", False)
            opts.setdefault("skip_instance_cache", True)
            try:
                fs = fsspec.filesystem(protocol, **opts)
            except (ImportError, ValueError) as exc:
                raise StoreError(f"HITCHFIT_STORE_URL={url}: cannot open a {protocol!r} store "
                                 f"({exc}); for S3 install the [s3] extra (s3fs)") from None
        self.fs = fs
        self._options = options

    def _path(self, key: str) -> str:
        return f"{self._base}/{_check_key(key)}" if self._base else _check_key(key)

    def child(self, prefix: str) -> FsspecStore:
        return FsspecStore(f"{self.url}/{_check_key(prefix)}", endpoint_url=self.endpoint_url,
                           fs=self.fs)

    def _error(self, what: str, key: str, exc: Exception) -> StoreError:
        return StoreError(f"the store {self.url} refused to {what} {key}: "
                          f"{type(exc).__name__}: {exc}")

    def put(self, key: str, data: bytes) -> None:
        try:
            self.fs.pipe_file(self._path(key), data)
        except OSError:
            raise
        except Exception as exc:  # botocore's errors are not OSErrors
            raise self._error("write", key, exc) from exc

    def get(self, key: str) -> bytes:
        try:
            return self.fs.cat_file(self._path(key))
        except FileNotFoundError:
            raise
        except Exception as exc:
            raise self._error("read", key, exc) from exc

    def exists(self, key: str) -> bool:
        try:
            return bool(self.fs.exists(self._path(key)))
        except Exception as exc:
            raise self._error("look up", key, exc) from exc

    def delete(self, key: str) -> None:
        try:
            self.fs.rm_file(self._path(key))
        except FileNotFoundError:
            pass
        except Exception as exc:
            raise self._error("delete", key, exc) from exc

    def delete_prefix(self, prefix: str) -> None:
        keys = [k for k, _ in self.list(prefix)]
        if keys:
            self.fs.rm([self._path(k) for k in keys])

    def list(self, prefix: str = "") -> Iterator[tuple[str, float]]:
        base = self._path(prefix) if prefix else self._base
        try:
            found = self.fs.find(base, detail=True)
        except FileNotFoundError:
            return
        strip = f"{self._base}/" if self._base else ""
        for path, info in sorted(found.items()):
            if info.get("type", "file") != "file":
                continue
            when = info.get("LastModified") or info.get("mtime") or info.get("created")
            if isinstance(when, datetime):
                when = when.timestamp()
            yield path.removeprefix(strip), float(when or 0.0)

    def touch(self, key: str) -> None:
        # An object's time is its last PUT: put its bytes again.
        with contextlib.suppress(FileNotFoundError):
            self.put(key, self.get(key))


def probe(store: Store) -> dict:
    """Whether ``store`` takes a write: a small object put and deleted (``{"path", "writable",
    "free_bytes", "error"}``, as :func:`app.storage.probe` for a directory)."""
    if isinstance(store, LocalStore):
        from app.storage import probe as probe_directory

        return probe_directory(store.root)
    out: dict = {"path": store.url, "writable": False, "free_bytes": None, "error": None}
    key = f".health-probe-{scratch.tag()}"
    try:
        store.put(key, b"\0")
        store.delete(key)
        out["writable"] = True
    except Exception as exc:  # any failure of the store is what the probe reports
        out["error"] = f"{type(exc).__name__}: {exc}"
    return out


def open_store(location: str | os.PathLike, *, endpoint_url: str | None = None) -> Store:
    """The store at ``location``: a path (or ``file://`` URL) is a :class:`LocalStore`, any
    other URL an :class:`FsspecStore`."""
    text = str(location)
    if text.startswith("file://"):
        return LocalStore(text.removeprefix("file://"))
    if is_url(text):
        return FsspecStore(text, endpoint_url=endpoint_url)
    return LocalStore(Path(text))
