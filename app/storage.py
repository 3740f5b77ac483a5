"""Whether the server's disks can take a write: the probe ``/health`` shows, and the error a
write that hit a full or read-only disk becomes.

A full disk or a read-only mount is not a bug and restarting the server does not cure it, so it
is reported as the storage's condition (``507 Insufficient Storage`` for the request, ``degraded``
with HTTP 200 on ``/health``), naming the directory and what to do.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
from pathlib import Path

from sqlalchemy.engine import Engine, make_url
from sqlalchemy.exc import OperationalError

from app.errors import StorageFull

__all__ = ["NO_SPACE_ERRNOS", "database_file", "probe", "storage_full", "storage_full_from_db"]

NO_SPACE_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EROFS})
"""The errors of a write that says nothing about the request: no space, quota, read-only."""

# What SQLite says when its file cannot take the write (sqlite3 error texts).
_SQLITE_NO_SPACE = ("database or disk is full", "readonly database", "disk i/o error")


def _free_bytes(path: Path) -> int | None:
    for p in (path, *path.parents):
        try:
            return shutil.disk_usage(p).free
        except OSError:
            continue
    return None


def _advice(path: Path, *, read_only: bool) -> str:
    if read_only:
        return f"{path} is on a read-only file system: remount it read-write"
    return (f"free space on the file system of {path} (or move the data directory, "
            "HITCHFIT_DATA_DIR, to a larger one)")


def storage_full(exc: OSError, directory: Path, what: str, *,
                 outcome: str = "nothing was stored", retry: str = "retry") -> StorageFull:
    """The error for ``exc``, an :data:`NO_SPACE_ERRNOS` failure writing ``what`` under
    ``directory``: what became of the request (``outcome``) and what to do again (``retry``)."""
    read_only = exc.errno == errno.EROFS
    free = _free_bytes(directory)
    cause = "the file system is read-only" if read_only else (
        "the disk is full" if exc.errno == errno.ENOSPC else "the disk quota is exhausted")
    return StorageFull(
        f"{what} could not be written to {directory}: {cause} ({os.strerror(exc.errno or 0)}); "
        f"{outcome}. {_advice(directory, read_only=read_only).capitalize()}, then {retry}",
        directory=str(directory), free_bytes=free)


def database_file(engine: Engine) -> Path | None:
    """The file of a SQLite database (``None`` for a server database or in-memory SQLite)."""
    url = make_url(str(engine.url))
    if url.get_backend_name() != "sqlite" or not url.database or url.database == ":memory:":
        return None
    return Path(url.database)


def storage_full_from_db(exc: OperationalError, engine: Engine, what: str) -> StorageFull | None:
    """The error for a SQLite write refused for want of space or a read-only file; ``None`` for
    any other database error (which is the database's, not the disk's)."""
    path = database_file(engine)
    text = str(exc.orig or exc).lower()
    if path is None or not any(s in text for s in _SQLITE_NO_SPACE):
        return None
    read_only = "readonly" in text
    directory = path.parent
    free = _free_bytes(directory)
    return StorageFull(
        f"{what} could not be recorded in the SQLite database {path}: "
        f"{'its file is read-only' if read_only else 'its disk is full'}; nothing was stored. "
        f"{_advice(directory, read_only=read_only).capitalize()}, then retry",
        directory=str(directory), free_bytes=free)


def probe(directory: Path) -> dict:
    """Whether one byte can be written, synced and removed under ``directory``, and its free space.

    Returns ``{"path", "writable", "free_bytes", "error"}``; a missing directory is created
    first (the server creates it at start-up, so its absence is itself a fault worth seeing).
    """
    directory = Path(directory)
    out: dict = {"path": str(directory), "writable": False, "free_bytes": _free_bytes(directory),
                 "error": None}
    name = directory / f".health-probe-{os.getpid()}"
    try:
        directory.mkdir(parents=True, exist_ok=True)
        # One byte, synced: a full tmpfs accepts an empty file and refuses its first page.
        fd = os.open(name, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"\0")
            os.fsync(fd)
        finally:
            os.close(fd)
        out["writable"] = True
    except OSError as exc:
        read_only = exc.errno == errno.EROFS
        out["error"] = (f"{os.strerror(exc.errno or 0)}: "
                        f"{_advice(directory, read_only=read_only)}"
                        if exc.errno in NO_SPACE_ERRNOS else f"{type(exc).__name__}: {exc}")
    finally:
        with contextlib.suppress(OSError):
            name.unlink(missing_ok=True)
    return out
