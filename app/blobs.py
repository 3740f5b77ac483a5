"""Content-addressed store of uploaded bytes.

A blob is named by the sha256 of its bytes (``<root>/ab/abcdef...``) in a :class:`app.store.Store`
(a directory or a bucket). A put is whole or absent for a reader (the store's write-then-rename,
or a bucket's whole-object PUT), and a crash leaves at worst a scratch file that
:meth:`BlobStore.sweep` removes once it is provably abandoned (:mod:`app.scratch`: several
servers may share the store). A read checks the bytes against the name, so a blob changed
behind the store's back is an error naming it rather than another run, and putting the same
bytes again repairs it. Callers' file names never become keys: they are metadata in the database.
"""

from __future__ import annotations

import hashlib
import re
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from app import scratch
from app.store import LocalStore, Store

__all__ = ["BlobStore", "DamagedBlobError", "sha256_hex"]

_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_KEY = re.compile(r"^([0-9a-f]{2})/([0-9a-f]{64})$")


def sha256_hex(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class DamagedBlobError(ValueError):
    """Stored bytes that no longer hash to their sha256 (changed behind the store's back)."""


class BlobStore:
    """Blobs under ``root`` (a directory, or a :class:`~app.store.Store`); safe for several
    processes, on several machines, writing the same blob at once."""

    def __init__(self, root: Path | str | Store):
        self.store = root if isinstance(root, Store) else LocalStore(Path(root))
        local = isinstance(self.store, LocalStore)
        self.root: Path | str = self.store.root if local else self.store.url
        self._local = local
        if local:
            # tmp/: where servers before app.store wrote their puts (swept, still there).
            (self.store.root / "tmp").mkdir(parents=True, exist_ok=True)

    def _key(self, sha256: str) -> str:
        if not isinstance(sha256, str) or not _SHA256.match(sha256):
            raise ValueError(f"not a sha256 hex digest: {sha256!r}")
        return f"{sha256[:2]}/{sha256}"

    def path(self, sha256: str) -> Path:
        """The file of blob ``sha256`` (a store that is a directory)."""
        path = self.store.local_path(self._key(sha256))
        if path is None:
            raise ValueError(f"the blob store {self.store.url} is not a directory")
        return path

    def name(self, sha256: str) -> str:
        """Where blob ``sha256`` is, for messages."""
        return self.store.name(self._key(sha256))

    def exists(self, sha256: str) -> bool:
        return self.store.exists(self._key(sha256))

    def put(self, data: bytes) -> str:
        """Store ``data`` (if not already there) and return its sha256."""
        digest = sha256_hex(data)
        key = self._key(digest)
        if self._local and self._intact(key, digest):
            # Young again: a sweep must not take it for an abandoned upload's before this
            # upload's row references it.
            self.store.touch(key)
            return digest
        # A bucket: reading it back to compare costs what writing it does, and the PUT makes
        # the object young as well.
        self.store.put(key, data)
        return digest

    def get(self, sha256: str) -> bytes:
        """The bytes of blob ``sha256``.

        Raises :class:`FileNotFoundError` if absent, :class:`DamagedBlobError` (naming where it
        is) if its bytes no longer hash to ``sha256``.
        """
        data = self.store.get(self._key(sha256))
        if sha256_hex(data) != sha256:
            raise DamagedBlobError(f"blob {sha256} is damaged: its bytes at "
                                   f"{self.name(sha256)} no longer hash to its name")
        return data

    def _intact(self, key: str, digest: str) -> bool:
        # A damaged blob is rewritten by the next put of its bytes (an upload of the same file).
        try:
            return sha256_hex(self.store.get(key)) == digest
        except FileNotFoundError:
            return False

    def delete(self, sha256: str) -> None:
        self.store.delete(self._key(sha256))

    def _listed(self) -> Iterator[tuple[str, float]]:
        for key, mtime in self.store.list(""):
            m = _KEY.match(key)
            if m and m.group(2).startswith(m.group(1)):
                yield m.group(2), mtime

    def __iter__(self) -> Iterator[str]:
        for digest, _ in sorted(self._listed()):
            yield digest

    def sweep(self, referenced: Callable[[], Iterable[str]], *, max_age_s: float) -> list[str]:
        """Remove what interrupted uploads provably abandoned; return what was removed.

        A scratch file (a directory store's half-written put) goes when
        :func:`app.scratch.abandoned` says so (older than ``max_age_s``, or its writer is gone
        from this host); a blob goes when no run references it and it is older than
        ``max_age_s`` (an upload in progress elsewhere writes its blobs before its row).
        ``referenced`` is called after the blobs are listed, so a row committed meanwhile keeps
        its blobs.
        """
        removed = []
        if isinstance(self.store, LocalStore):
            root = self.store.root
            # tmp/: where servers before this store wrote their puts.
            legacy = list((root / "tmp").iterdir()) if (root / "tmp").is_dir() else []
            for f in legacy + list(self.store.scratch_files()):
                if f.is_file() and scratch.abandoned(f, max_age_s):
                    f.unlink(missing_ok=True)
                    removed.append(f.relative_to(root).as_posix())
        now = time.time()
        old = [digest for digest, mtime in self._listed() if now - mtime > max_age_s]
        if old:
            keep = set(referenced())
            for digest in old:
                if digest not in keep:
                    self.delete(digest)
                    removed.append(digest)
        return removed
