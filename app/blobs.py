"""Content-addressed store of uploaded bytes.

A blob is named by the sha256 of its bytes (``<root>/ab/abcdef...``), written to a temporary file
in the store and renamed into place, so a reader never sees a partial blob and a crash leaves at
worst a temporary file that :meth:`BlobStore.sweep` removes once it is provably abandoned
(:mod:`app.scratch`: several servers may share the store). A read checks the bytes against the
name, so a blob changed on disk is an error rather than another run, and putting the same bytes
again repairs it. Callers' file names never become paths: they are metadata in the database.
"""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from app import scratch

__all__ = ["BlobStore", "DamagedBlobError", "sha256_hex"]

_SHA256 = re.compile(r"^[0-9a-f]{64}$")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class DamagedBlobError(ValueError):
    """A blob whose bytes no longer hash to its name (changed on disk behind the store's back)."""


class BlobStore:
    """Blobs under ``root``; safe for several processes writing the same blob at once."""

    def __init__(self, root: Path | str):
        self.root = Path(root)
        self._tmp = self.root / "tmp"
        self._tmp.mkdir(parents=True, exist_ok=True)

    def path(self, sha256: str) -> Path:
        if not _SHA256.match(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return self.root / sha256[:2] / sha256

    def exists(self, sha256: str) -> bool:
        return self.path(sha256).is_file()

    def put(self, data: bytes) -> str:
        """Store ``data`` (if not already there) and return its sha256."""
        digest = sha256_hex(data)
        final = self.path(digest)
        if self._intact(final, digest):
            # Young again: a sweep must not take it for an abandoned upload's before this
            # upload's row references it.
            with contextlib.suppress(FileNotFoundError):
                os.utime(final)
            return digest
        final.parent.mkdir(parents=True, exist_ok=True)
        self._tmp.mkdir(exist_ok=True)  # the store may have been removed under a running server
        fd, tmp_name = tempfile.mkstemp(dir=self._tmp, prefix=f"put-{scratch.tag()}-")
        try:
            with os.fdopen(fd, "wb") as fh:
                fh.write(data)
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp_name, final)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise
        return digest

    def get(self, sha256: str) -> bytes:
        """The bytes of blob ``sha256``.

        Raises :class:`FileNotFoundError` if absent, :class:`DamagedBlobError` if its bytes no
        longer hash to ``sha256``.
        """
        data = self.path(sha256).read_bytes()
        if sha256_hex(data) != sha256:
            raise DamagedBlobError(f"blob {sha256} is damaged: its bytes no longer hash to its name")
        return data

    @staticmethod
    def _intact(path: Path, digest: str) -> bool:
        # A damaged blob is rewritten by the next put of its bytes (an upload of the same file).
        try:
            return sha256_hex(path.read_bytes()) == digest
        except FileNotFoundError:
            return False

    def delete(self, sha256: str) -> None:
        self.path(sha256).unlink(missing_ok=True)

    def __iter__(self) -> Iterator[str]:
        for sub in sorted(self.root.iterdir()):
            if sub.is_dir() and len(sub.name) == 2:
                for f in sorted(sub.iterdir()):
                    if _SHA256.match(f.name):
                        yield f.name

    def sweep(self, referenced: Callable[[], Iterable[str]], *, max_age_s: float) -> list[str]:
        """Remove what interrupted uploads provably abandoned; return what was removed.

        A temporary file goes when :func:`app.scratch.abandoned` says so (older than
        ``max_age_s``, or its writer is gone from this host); a blob goes when no run
        references it and it is older than ``max_age_s`` (an upload in progress elsewhere writes
        its blobs before its row). ``referenced`` is called after the blobs are listed, so a
        row committed meanwhile keeps its blobs.
        """
        removed = []
        for f in list(self._tmp.iterdir()) if self._tmp.is_dir() else []:
            if scratch.abandoned(f, max_age_s):
                f.unlink(missing_ok=True)
                removed.append(f"tmp/{f.name}")
        now = time.time()
        old = []
        for digest in list(self):
            try:
                if now - self.path(digest).stat().st_mtime > max_age_s:
                    old.append(digest)
            except FileNotFoundError:
                continue
        if old:
            keep = set(referenced())
            for digest in old:
                if digest not in keep:
                    self.delete(digest)
                    removed.append(digest)
        return removed
