"""A finished fit's plots: drawn when first asked for, then kept with the fit's files.

A fit's worker draws no plot (:mod:`app.worker`): it writes ``plot-data.npz``, what every plot
is drawn from, and lists each plot among the fit's artifacts. :func:`plot_file` answers a plot
request with ``fits/<id>/plots/<name>.<png|svg>`` of the store (:mod:`app.fit_files`: a
directory or a bucket; the plot's bytes checked against the sha256 recorded when it was kept,
a kept plot that fails drawn again), drawing it first when it is not there:

- one draw per file per server: the request that finds the file missing takes a lock of that
  fit's file; a second request for it waits on the lock and then serves what the first drew.
  Requests for other plots draw in turn: matplotlib's math-text parser is one per process and
  breaks when two threads use it at once, so every draw of the process holds
  :func:`optim.figures.drawing` (most of a draw holds the GIL anyway);
- several servers on one store (docs/replicas.md) may draw the same plot at once: each puts
  its bytes whole (a directory: under a scratch name that says who wrote it, :mod:`app.scratch`,
  renamed into place; a bucket: one PUT), so a reader sees a whole file or none, and the
  second puts the same bytes in place of the first's;
- a plot file that is lost (deleted, a cleaned cache) is drawn again on its next request; a
  fit whose ``plot-data.npz`` is lost can draw nothing more (:class:`app.errors.NotFound`);
- the cache is the fit's files, so whatever removes a fit's files removes its plots.

Drawing happens in the request's thread: the plot route is a plain function, which FastAPI
runs in its thread pool, off the event loop.
"""

from __future__ import annotations

import logging
import os
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy.orm import Session, sessionmaker

from app import scratch
from app.errors import NotFound, StoredBytesDamaged
from app.fit_files import FitFiles

__all__ = ["Plot", "StoredFit", "plot_file"]

log = logging.getLogger("hitchfit.app")

_SCRATCH = ".partial-"


@dataclass(frozen=True)
class Plot:
    """A plot ready to serve: its bytes (read back checked, or just drawn), or its file (a
    fit directory's, unchecked); ``path`` is its file when there is one.

    ``drawn_s`` is how long this request spent drawing it (``None``: it was there already, or
    another request drew it while this one waited).
    """

    path: Path | None
    content: bytes | None = None
    drawn_s: float | None = None


class _KeyedLocks:
    """One lock per key, forgotten once nobody holds or waits for it."""

    def __init__(self) -> None:
        self._guard = threading.Lock()
        self._locks: dict[str, list] = {}  # key -> [lock, holders and waiters]

    @contextmanager
    def hold(self, key: str) -> Iterator[None]:
        with self._guard:
            entry = self._locks.setdefault(key, [threading.Lock(), 0])
            entry[1] += 1
        try:
            with entry[0]:
                yield
        finally:
            with self._guard:
                entry[1] -= 1
                if entry[1] == 0:
                    del self._locks[key]

    def __len__(self) -> int:
        with self._guard:
            return len(self._locks)


_LOCKS = _KeyedLocks()
"""Per process, so per server: every app of a process shares it (keys are absolute paths)."""


_REUSABLE: dict[str, object] = {}
"""Plot kind -> the figure last drawn of that kind; used only under optim.figures.drawing()."""


@dataclass(frozen=True)
class StoredFit:
    """A finished fit whose files are in the store (:mod:`app.fit_files`): its plot data and
    its plots are read back checked against their sha256, and plots drawn are kept there."""

    files: FitFiles
    factory: sessionmaker[Session]
    fit_id: str


def plot_file(fit: Path | StoredFit, file_name: str, *, abandoned_after_s: float = 3600.0
              ) -> Plot:
    """Plot ``file_name`` (``<name>.png`` or ``<name>.svg``) of ``fit``, drawn from its
    ``plot-data.npz`` if it is not kept yet: a fit directory (its ``plots/``), or a
    :class:`StoredFit`.

    ``abandoned_after_s``: scratch files of draws that did not finish (a server killed while
    drawing) older than this are removed when the fit's next plot is drawn.

    Raises
    ------
    NotFound
        The plot is not drawn and the fit's plot data is gone or unreadable.
    StoredBytesDamaged
        The fit's plot data in the store is not what was written (a kept plot that is not is
        drawn again instead).
    """
    if isinstance(fit, StoredFit):
        return _stored_plot(fit, file_name, abandoned_after_s)
    fit_dir = fit
    target = fit_dir / "plots" / file_name
    if target.is_file():
        return Plot(target)
    with _LOCKS.hold(str(target.resolve())):
        if target.is_file():  # drawn by the request this one waited for
            return Plot(target)
        content, drawn_s = _timed_draw(fit_dir, file_name)
        try:
            _store(target, content, abandoned_after_s)
        except OSError as exc:
            # The plot is right; only keeping it failed (a full or read-only disk): serve it,
            # and the next request draws it again.
            log.warning("cannot keep plot %s of fit %s: %s", file_name, fit_dir.name, exc)
            return Plot(None, content, drawn_s)
        return Plot(target, None, drawn_s)


def _timed_draw(fit_dir: Path, file_name: str) -> tuple[bytes, float]:
    t0 = time.perf_counter()
    content = _draw(fit_dir, file_name)
    drawn_s = time.perf_counter() - t0
    log.info("drew plot %s of fit %s in %.2f s", file_name, fit_dir.name, drawn_s)
    return content, drawn_s


def _kept(fit: StoredFit, rel: str) -> bytes | None:
    try:
        return fit.files.read(fit.factory, fit.fit_id, rel)
    except StoredBytesDamaged as exc:
        # A cache entry: never served damaged, drawn again from the (checked) plot data.
        log.warning("%s; drawing it again", exc)
        fit.files.forget(fit.factory, fit.fit_id, rel)
        return None


def _stored_plot(fit: StoredFit, file_name: str, abandoned_after_s: float) -> Plot:
    from optim.plots import PLOT_DATA_FILE

    rel = f"plots/{file_name}"
    local = fit.files.directory(fit.fit_id)
    path = None if local is None else local / rel
    content = _kept(fit, rel)
    if content is not None:
        return Plot(path, content)
    with _LOCKS.hold(fit.files.name(fit.fit_id, rel)):
        content = _kept(fit, rel)
        if content is not None:  # drawn by the request this one waited for
            return Plot(path, content)
        with tempfile.TemporaryDirectory(prefix="hitchfit-plot-") as tmp:
            # The plot data, checked against its sha256, where the drawing reads it.
            fit_dir = Path(tmp) / fit.fit_id
            fit_dir.mkdir()
            data = fit.files.read(fit.factory, fit.fit_id, PLOT_DATA_FILE)
            if data is not None:
                (fit_dir / PLOT_DATA_FILE).write_bytes(data)
            content, drawn_s = _timed_draw(fit_dir, file_name)
        try:
            if local is not None:
                _sweep_scratch(local / "plots", abandoned_after_s)
            fit.files.keep(fit.factory, fit.fit_id, rel, content)
        except OSError as exc:
            log.warning("cannot keep plot %s of fit %s: %s", file_name, fit.fit_id, exc)
            return Plot(None, content, drawn_s)
        return Plot(path, content, drawn_s)


def _draw(fit_dir: Path, file_name: str) -> bytes:
    from optim.figures import drawing, figure_bytes
    from optim.plots import PLOT_DATA_FILE, PlotData, PlotDataError, draw_plot

    name, _, fmt = file_name.rpartition(".")
    source = fit_dir / PLOT_DATA_FILE
    try:
        data = PlotData.load(source, names=[name])
        with drawing():  # matplotlib's math-text parser is one per process: threads take turns
            kind = data.kind(name)
            # A figure of the kind drawn before is redrawn with these data (the same bytes as a
            # new one, in two thirds of the time); taken out while in use, kept only when whole.
            fig = draw_plot(data, name, reuse=_REUSABLE.pop(kind, None))
            content = figure_bytes(fig, (fmt,))[fmt]
            _REUSABLE[kind] = fig
            return content
    except (PlotDataError, KeyError) as exc:
        reason = ("its plot data is gone from the store" if not source.exists()
                  else f"its plot data cannot be read ({exc})")
        raise NotFound(f"fit {fit_dir.name}'s plot {file_name} is not drawn yet and cannot be: "
                       f"{reason}; fit again") from None


def _sweep_scratch(directory: Path, abandoned_after_s: float) -> None:
    if not directory.is_dir():
        return
    for other in directory.iterdir():
        if _SCRATCH in other.name and scratch.abandoned(other, abandoned_after_s):
            other.unlink(missing_ok=True)


def _store(target: Path, content: bytes, abandoned_after_s: float) -> None:
    target.parent.mkdir(parents=True, exist_ok=True)
    _sweep_scratch(target.parent, abandoned_after_s)
    # Unique per server: within one, the lock lets one thread at a time write this file.
    part = target.with_name(f"{target.name}{_SCRATCH}{scratch.tag()}")
    try:
        part.write_bytes(content)
        os.replace(part, target)
    finally:
        part.unlink(missing_ok=True)
