"""A fit's files in the store: written aside, published under the fit's claim, read back checked.

A fit's execution writes its reports and plot data into a directory of its own
(:meth:`FitFiles.partial`): beside the fits in a store that is a directory, so that publishing is
one rename, else a temporary directory of the worker. :meth:`FitFiles.publish` puts them under
``fits/<id>/`` (a directory store: the rename; a bucket: one whole-object PUT per file) inside the
transaction that records the fit succeeded, whose ``fit_files`` rows hold each file's sha256
(:func:`digests`). Every read (:meth:`FitFiles.read`) checks the bytes against their row and
refuses bytes that differ (:class:`~app.errors.StoredBytesDamaged`, naming the object). Plots
drawn on request are kept the same way (:meth:`FitFiles.keep`). Files of fits from before the
``fit_files`` table have no rows; those are served as they are from a directory store.
"""

from __future__ import annotations

import logging
import os
import shutil
import tempfile
from pathlib import Path

from sqlalchemy import delete
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from app import scratch
from app.blobs import sha256_hex
from app.errors import StoredBytesDamaged
from app.store import LocalStore, Store
from app.tables import FitFileRow

__all__ = ["FitFiles", "digests"]

log = logging.getLogger("hitchfit.app")


def digests(directory: Path) -> dict[str, tuple[str, int]]:
    """``relative path -> (sha256, size)`` of every file under ``directory``."""
    out: dict[str, tuple[str, int]] = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        data = path.read_bytes()
        out[path.relative_to(directory).as_posix()] = (sha256_hex(data), len(data))
    return out


class FitFiles:
    """The fits' files in ``store`` (keys ``fits/<id>/<path>``)."""

    def __init__(self, store: Store):
        self.store = store.child("fits")

    @property
    def local(self) -> bool:
        return isinstance(self.store, LocalStore)

    def directory(self, fit_id: str) -> Path | None:
        """The fit's directory when the store is a directory."""
        return self.store.local_path(fit_id)

    def name(self, fit_id: str, path: str) -> str:
        return self.store.name(f"{fit_id}/{path}")

    def partial(self, fit_id: str) -> Path:
        """A new empty directory to write fit ``fit_id``'s files in before :meth:`publish`."""
        if self.local:
            root = self.store.local_path(fit_id).parent
            root.mkdir(parents=True, exist_ok=True)
            part = root / f"{fit_id}.partial-{scratch.tag()}"
            shutil.rmtree(part, ignore_errors=True)
            part.mkdir(parents=True)
            return part
        return Path(tempfile.mkdtemp(prefix=f"hitchfit-{fit_id}-{scratch.tag()}-"))

    def scratch_root(self, fit_id: str) -> Path:
        """Where :meth:`partial` writes (what a full disk is reported against)."""
        if self.local:
            return self.store.local_path(fit_id).parent
        return Path(tempfile.gettempdir())

    def publish(self, fit_id: str, partial: Path) -> None:
        """Put the files of ``partial`` in place of fit ``fit_id``'s (called under its claim)."""
        if self.local:
            final = self.store.local_path(fit_id)
            shutil.rmtree(final, ignore_errors=True)
            os.replace(partial, final)
            return
        self.store.delete_prefix(fit_id)
        for path in sorted(p for p in partial.rglob("*") if p.is_file()):
            self.store.put(f"{fit_id}/{path.relative_to(partial).as_posix()}", path.read_bytes())

    def read(self, factory: sessionmaker[Session], fit_id: str, path: str) -> bytes | None:
        """The bytes of fit ``fit_id``'s file ``path``, checked against its sha256; ``None``
        when it is not in the store (or, drawn on request, not recorded yet).

        Raises
        ------
        StoredBytesDamaged
            The bytes in the store differ from those written.
        """
        with factory() as session:
            row = session.get(FitFileRow, (fit_id, path))
            expected = None if row is None else row.sha256
            # Every fit published since fit_files has a row for its report.json.
            legacy = row is None and session.get(FitFileRow, (fit_id, "report.json")) is None
        if expected is None and not (legacy and self.local):
            return None
        try:
            data = self.store.get(f"{fit_id}/{path}")
        except FileNotFoundError:
            return None
        digest = None if expected is None else sha256_hex(data)
        if digest != expected:
            where = self.name(fit_id, path)
            log.error("fit %s: %s is damaged (sha256 %s, not %s)", fit_id, where, digest,
                      expected)
            raise StoredBytesDamaged(
                f"fit {fit_id}'s file {path} is damaged in the store: the bytes of {where} do "
                f"not hash to the sha256 recorded when they were written ({expected}); they are "
                "not served. Fit again to write the fit's files anew", fit_id=fit_id, file=path,
                object=where)
        return data

    def keep(self, factory: sessionmaker[Session], fit_id: str, path: str, data: bytes) -> None:
        """Store ``data`` as fit ``fit_id``'s file ``path`` and record its sha256 (a plot drawn
        on request; several servers may keep the same plot at once)."""
        self.store.put(f"{fit_id}/{path}", data)
        digest = sha256_hex(data)
        with factory() as session:
            row = session.get(FitFileRow, (fit_id, path))
            if row is not None:
                row.sha256, row.size_bytes = digest, len(data)
            else:
                session.add(FitFileRow(fit_id=fit_id, path=path, sha256=digest,
                                       size_bytes=len(data)))
            try:
                session.commit()
            except IntegrityError:  # another server recorded it first: the same drawing
                session.rollback()

    def forget(self, factory: sessionmaker[Session], fit_id: str, path: str) -> None:
        """Remove a damaged file and its row (a plot, which is drawn again)."""
        self.store.delete(f"{fit_id}/{path}")
        with factory() as session:
            session.execute(delete(FitFileRow).where(FitFileRow.fit_id == fit_id,
                                                     FitFileRow.path == path))
            session.commit()

    def delete(self, fit_id: str) -> None:
        """Remove every file of fit ``fit_id`` from the store."""
        self.store.delete_prefix(fit_id)

    def fit_ids(self) -> dict[str, float]:
        """The fits with files in the store and their newest file's time."""
        out: dict[str, float] = {}
        for key, mtime in self.store.list(""):
            head = key.split("/", 1)[0]
            if "/" in key and ".partial-" not in head:
                out[head] = max(out.get(head, 0.0), mtime)
        return out
