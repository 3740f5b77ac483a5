"""The one start-up clean-up: what a crash or a hard stop of the previous server left behind.

- fits left ``running`` become ``failed`` as interrupted, and queued fits whose cancel was asked
  become ``cancelled`` (:func:`app.fit_store.recover_interrupted`, which says why they are not
  re-queued);
- half-written report directories (``<fits>/<id>.partial-<pid>``) and half-written analyses
  (``<analyses>/<id>.partial-*``) are removed: they are derived data, and their writer is gone;
- blob files that no run references (an upload interrupted between its bytes and its row) are
  removed.

It runs before the runner starts, so no worker of this server can be writing any of these.
"""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from app import fit_store
from app.blobs import BlobStore
from app.tables import RunFileRow

__all__ = ["clean_up"]

log = logging.getLogger("hitchfit.app")


def _remove_partials(directory: Path | None) -> int:
    if directory is None or not directory.is_dir():
        return 0
    partials = [d for d in directory.iterdir() if ".partial-" in d.name]
    for d in partials:
        shutil.rmtree(d, ignore_errors=True)
    return len(partials)


def clean_up(factory: sessionmaker[Session], fits_dir: Path, *, analyses_dir: Path | None = None,
             blobs: BlobStore | None = None) -> dict[str, int]:
    """Recover from the previous server's end (see the module docstring).

    Returns
    -------
    dict
        How many fits were ``failed`` and ``cancelled``, partial directories removed
        (``partials``) and stray blobs removed (``blobs``).
    """
    counts = fit_store.recover_interrupted(factory)
    if counts["failed"]:
        log.warning("%d fit(s) were running when the server stopped; marked failed",
                    counts["failed"])
    counts["partials"] = _remove_partials(fits_dir) + _remove_partials(analyses_dir)
    counts["blobs"] = 0
    if blobs is not None:
        with factory() as session:
            referenced = set(session.scalars(select(RunFileRow.sha256)))
        swept = blobs.sweep(referenced)
        counts["blobs"] = len(swept)
        if swept:
            log.info("removed %d stray blob file(s) left by an interrupted upload", len(swept))
    return counts
