"""Start-up and the periodic sweep: what a dead server left behind, touching nothing a live
neighbour (another server on the same database or data directory) may still be using.

- :func:`hold_sqlite` makes sure a SQLite database has one server: the second is refused with
  a message saying why (several servers need PostgreSQL, docs/replicas.md);
- fits: :func:`app.fit_store.recover_at_start_up` touches only what this server provably owned
  (on SQLite, as the only server, every fit left ``running``; on PostgreSQL nothing: the reapers
  recover fits whose lease expired);
- half-written report directories (``<fits>/<id>.partial-<tag>``), half-written analyses and
  temporary blob files are removed once provably abandoned (:mod:`app.scratch`: older than
  ``HITCHFIT_ABANDONED_AFTER_S``, or written by a process that no longer exists on this host);
  blob files that no run references, once older than that age; a fit's files in the store
  (``HITCHFIT_STORE_URL``, a directory or a bucket) whose fit has no row, once that old.

:func:`sweep` is the file part alone; the runner's heartbeat calls it now and then.
"""

from __future__ import annotations

import fcntl
import logging
import os
import shutil
import time
from pathlib import Path
from typing import IO

from sqlalchemy import make_url, select
from sqlalchemy.orm import Session, sessionmaker

from app import fit_store, scratch
from app.blobs import BlobStore
from app.errors import StartupRefused
from app.fit_files import FitFiles
from app.tables import FitRow, RunFileRow

__all__ = ["clean_up", "hold_sqlite", "sweep"]

log = logging.getLogger("hitchfit.app")


def hold_sqlite(url: str) -> IO[bytes] | None:
    """Lock the SQLite database of ``url`` for this process (held until the returned file is
    closed or the process ends, however it ends); ``None`` for other databases.

    Raises
    ------
    StartupRefused
        Another live process holds it.
    """
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite" or not parsed.database \
            or parsed.database == ":memory:":
        return None
    path = Path(parsed.database).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = (path.parent / f"{path.name}.server-lock").open("a+b")
    try:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.seek(0)
        holder = lock.read().decode(errors="replace").strip() or "another process"
        lock.close()
        raise StartupRefused(
            f"another hitchfit server ({holder}) is running on the SQLite database {path}. "
            "SQLite serves one server process on one host: stop the other server, give this "
            "one its own HITCHFIT_DATA_DIR, or run several servers on one PostgreSQL database "
            "(HITCHFIT_DATABASE_URL=postgresql+psycopg://...)", database=str(path)) from None
    lock.seek(0)
    lock.truncate()
    lock.write(f"pid {os.getpid()}".encode())
    lock.flush()
    return lock


def _remove_partials(directory: Path | None, max_age_s: float) -> int:
    if directory is None or not directory.is_dir():
        return 0
    removed = 0
    for d in list(directory.iterdir()):
        if ".partial-" in d.name and scratch.abandoned(d, max_age_s):
            shutil.rmtree(d, ignore_errors=True)
            removed += 1
    return removed


def sweep(factory: sessionmaker[Session], fits_dir: Path, *, analyses_dir: Path | None = None,
          blobs: BlobStore | None = None, files: FitFiles | None = None,
          max_age_s: float) -> dict[str, int]:
    """Remove the provably abandoned files of the data directory and the store (see the module
    docstring).

    Returns
    -------
    dict
        How many partial directories (``partials``), blob or temporary files (``blobs``) and
        fits' files in the store that no fit owns (``fit_files``) were removed.
    """
    local_fits = files.directory("x").parent if files is not None and files.local else None
    counts = {"partials": _remove_partials(fits_dir, max_age_s)
              + (_remove_partials(local_fits, max_age_s)
                 if local_fits is not None and local_fits != fits_dir else 0)
              + _remove_partials(analyses_dir, max_age_s), "blobs": 0, "fit_files": 0}
    if files is not None:
        counts["fit_files"] = _sweep_fit_files(factory, files, max_age_s)
    if blobs is not None:
        def referenced() -> set[str]:
            with factory() as session:
                return set(session.scalars(select(RunFileRow.sha256)))

        swept = blobs.sweep(referenced, max_age_s=max_age_s)
        counts["blobs"] = len(swept)
        if swept:
            log.info("removed %d abandoned blob or temporary file(s) of interrupted uploads",
                     len(swept))
    return counts


def _sweep_fit_files(factory: sessionmaker[Session], files: FitFiles, max_age_s: float) -> int:
    """Remove the files of fits that have no row (their fit is gone: only a fit's success
    publishes its files, under its row), once older than ``max_age_s``."""
    now = time.time()
    old = {fid for fid, mtime in files.fit_ids().items() if now - mtime > max_age_s}
    if not old:
        return 0
    with factory() as session:
        known = set(session.scalars(select(FitRow.id).where(FitRow.id.in_(sorted(old)))))
    gone = sorted(old - known)
    for fid in gone:
        files.delete(fid)
    if gone:
        log.info("removed the files of %d fit(s) that no longer exist from the store %s",
                 len(gone), files.store.url)
    return len(gone)


def clean_up(factory: sessionmaker[Session], fits_dir: Path, *, analyses_dir: Path | None = None,
             blobs: BlobStore | None = None, files: FitFiles | None = None,
             sole_server: bool = True, max_attempts: int = 3,
             max_age_s: float = 3600.0) -> dict[str, int]:
    """Recover from the previous server's end (see the module docstring).

    Parameters
    ----------
    sole_server
        No other server can be using the database (SQLite, whose lock this process holds).

    Returns
    -------
    dict
        How many fits were ``requeued``, ``failed`` and ``cancelled``, partial directories
        removed (``partials``) and blob or temporary files removed (``blobs``).
    """
    fits = fit_store.recover_at_start_up(factory, sole_server=sole_server,
                                         max_attempts=max_attempts)
    counts = {what: len(ids) for what, ids in fits.items()}
    if counts["requeued"] or counts["failed"]:
        log.warning("%d fit(s) were running when the previous server stopped: %d queued again, "
                    "%d failed (attempts used up)", counts["requeued"] + counts["failed"],
                    counts["requeued"], counts["failed"])
    counts.update(sweep(factory, fits_dir, analyses_dir=analyses_dir, blobs=blobs, files=files,
                        max_age_s=max_age_s))
    return counts
