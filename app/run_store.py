"""Runs at rest: an upload becomes blobs plus a database row, and a row becomes a Run again.

The database holds what a run is (its files by sha256, how to interpret them, its summary); the
blob store holds the bytes. An upload is validated completely (read, interpreted, summarised)
before anything is stored, so a bad file leaves neither a row nor a blob behind. Runs are rebuilt
from their bytes with the reader, never unpickled.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from sqlalchemy import select
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

from app import fit_store
from app.blobs import BlobStore, DamagedBlobError
from app.errors import NotFound, RunBytesLost, UnknownChannel, UnknownRuns, UploadRejected
from app.storage import NO_SPACE_ERRNOS, storage_full, storage_full_from_db
from app.tables import RunFileRow, RunRow, new_id, utcnow
from model.errors import RunFormatError
from model.formats.zipped import ZipLimits, is_zip, read_zip
from model.jsonsafe import json_safe
from model.run import Run
from model.summary import summarize  # the same record as `hitchfit inspect --json`
from model.units import SI_UNITS, si_factor

__all__ = [
    "CANONICAL_COLUMNS",
    "StoredUpload",
    "StoredZip",
    "clean_file_name",
    "delete_run",
    "delete_run_blobs",
    "get_row",
    "get_rows",
    "new_id",
    "read_upload",
    "rebuild_run",
    "rows_by_id",
    "run_columns",
    "store_upload",
    "store_zip",
]

log = logging.getLogger("hitchfit.app")

MAX_FILES_PER_RUN = 2

ONE_RUN = ("one CSV, MAT or MDF4 (.mf4) file, or an .erd+.bin pair, or a .vs+.vsb pair")
"""What one run's upload is, for messages."""

CANONICAL_COLUMNS: dict[str, tuple[str, str]] = {
    "time_s": ("time_s", "s"),
    "speed_mps": ("speed_mps", "m/s"),
    "accel_mps2": ("accel_mps2", "m/s2"),
    "displacement_m": ("displacement_m", "m"),
    "hitch_fx_N": ("hitch_fx_N", "N"),
    "hitch_fz_N": ("hitch_fz_N", "N"),
    "brake_MPa": ("brake_MPa", "MPa"),
    "trailer_speed_mps": ("trailer_speed_mps", "m/s"),
    "trailer_accel_mps2": ("trailer_accel_mps2", "m/s2"),
}
"""The run's canonical SI channels: column name -> (Run attribute, unit)."""


def clean_file_name(name: str | None, index: int) -> str:
    """The caller's file name reduced to a bare name for messages and pairing (never a path)."""
    base = (name or "").replace("\\", "/").rsplit("/", 1)[-1].strip()
    base = "".join(ch for ch in base if ch.isprintable())[:255]
    return base or f"upload-{index + 1}"


def _read(files: dict[str, bytes], build: dict[str, Any]) -> Run:
    from model.formats import read_run_files  # the formats engineer's reader

    return read_run_files(files, **build)


def _build_options(name: str | None, payload_kg: float | None, speed_kmh: float | None,
                   channel_map: dict[str, str] | None) -> dict[str, Any]:
    build: dict[str, Any] = {}
    if name:
        build["name"] = name
    if payload_kg is not None:
        build["payload_kg"] = float(payload_kg)
    if speed_kmh is not None:
        build["speed_kmh"] = float(speed_kmh)
    if channel_map:
        build["channel_map"] = dict(sorted(channel_map.items()))
    return build


@dataclass
class StoredUpload:
    row: RunRow
    created: bool


def read_upload(files: Sequence[tuple[str, bytes]], *, name: str | None = None,
                payload_kg: float | None = None, speed_kmh: float | None = None,
                channel_map: dict[str, str] | None = None) -> tuple[Run, dict[str, bytes], dict]:
    """Read and interpret an upload.

    Raises
    ------
    UploadRejected
        Not one run's files.
    RunFormatError
        A file that cannot be read or used, naming it and where.
    """
    if not files:
        raise UploadRejected(f"no file uploaded: send the run as multipart field 'files' "
                             f"({ONE_RUN}), or one .zip of runs")
    if len(files) > 1 and any(is_zip(data) for _, data in files):
        raise UploadRejected("a .zip is uploaded alone: send it as the only file of the request "
                             "(it may hold any number of runs)")
    if len(files) > MAX_FILES_PER_RUN:
        raise UploadRejected(f"{len(files)} files uploaded as one run; a run is {ONE_RUN}: "
                             "upload one run per request, or all of them in one .zip")
    named: dict[str, bytes] = {}
    for i, (fname, data) in enumerate(files):
        clean = clean_file_name(fname, i)
        if clean in named:
            raise UploadRejected(f"two uploaded files are both named {clean!r}; a pair needs "
                                 "its two files (e.g. run.erd and run.bin)", file=clean)
        named[clean] = data
    build = _build_options(name, payload_kg, speed_kmh, channel_map)
    try:
        run = _read(named, build)
    except RunFormatError:
        raise
    except Exception as exc:  # a reader bug must still answer the caller, not crash the request
        log.exception("reader failed on upload %s", ", ".join(named))
        raise RunFormatError(f"the file could not be read ({type(exc).__name__}: {exc}); check "
                             "that it is a TruckSim/CarSim CSV, ERD, VS or MAT output or an MDF4 "
                             "(.mf4) measurement", source=", ".join(named)) from exc
    return run, named, build


def store_upload(factory: sessionmaker[Session], blobs: BlobStore,
                 files: Sequence[tuple[str, bytes]], **kwargs: Any) -> StoredUpload:
    """Validate an upload and store it; the same upload twice returns the first run."""
    run, named, build = read_upload(files, **kwargs)
    return _store_run(factory, blobs, run, named, build)


@dataclass
class StoredZip:
    """The runs of one zip (member path, stored run) and its skipped members."""

    runs: list[tuple[str, StoredUpload]]
    skipped: list[dict[str, str]]


def store_zip(factory: sessionmaker[Session], blobs: BlobStore, data: bytes, *, source: str,
              max_unzipped_bytes: int, name: str | None = None,
              payload_kg: float | None = None, speed_kmh: float | None = None,
              channel_map: dict[str, str] | None = None) -> StoredZip:
    """Read every run of a zip (:func:`model.formats.zipped.read_zip`) and store each.

    Payload, speed and channel map apply to every run. A zip refused as a whole (unsafe, over a
    limit, unreadable) stores nothing; a run already stored is returned as it is. If storing
    fails part way, the runs this call created are removed again.

    Raises
    ------
    UnsafeZipError, ZipLimitError
        The zip as a whole is refused.
    UploadRejected
        A ``name`` (each run is named from its header or folder), or no run in the zip.
    RunFormatError
        Not a readable zip.
    """
    if name:
        raise UploadRejected("a name cannot be given with a .zip: each run in it is named from "
                             "its title, else its folder; rename the runs' folders or upload "
                             "the run alone to name it")
    limits = ZipLimits(max_unzipped_bytes=max_unzipped_bytes)
    cmap = dict(sorted(channel_map.items())) if channel_map else None
    try:
        contents = read_zip(data, source=source, limits=limits, payload_kg=payload_kg,
                            speed_kmh=speed_kmh, channel_map=cmap)
    except RunFormatError:
        raise
    except Exception as exc:  # a reader bug must still answer the caller, not crash the request
        log.exception("reading zip %s failed", source)
        raise RunFormatError(f"the zip could not be read ({type(exc).__name__}: {exc})",
                             source=source) from exc
    if not contents.runs:
        raise UploadRejected(f"no run in {source}: {len(contents.skipped)} member(s), none a run "
                             f"({ONE_RUN}); 'skipped' says why for each",
                             file=source, skipped=contents.skipped)
    stored: list[tuple[str, StoredUpload]] = []
    try:
        for zr in contents.runs:
            named = {clean_file_name(path, i): blob for i, (path, blob) in enumerate(zr.files.items())}
            stored.append((next(iter(zr.files)), _store_run(factory, blobs, zr.run, named,
                                                            dict(zr.build))))
    except BaseException:
        _forget_created([s for _, s in stored if s.created], factory, blobs)
        raise
    return StoredZip(runs=stored, skipped=contents.skipped)


def _forget_created(created: Sequence[StoredUpload], factory: sessionmaker[Session],
                    blobs: BlobStore) -> None:
    digests: list[str] = []
    with factory() as session:
        for s in created:
            row = session.get(RunRow, s.row.id)
            if row is not None:
                digests += delete_run(session, row)
        session.commit()
    delete_run_blobs(factory, blobs, digests)


def _put_all(blobs: BlobStore, named: dict[str, bytes], order: Sequence[str],
             digests: list[str]) -> None:
    """Put each file's bytes, appending its digest to ``digests`` (so a failure part way leaves
    the caller the list of what to remove); a full or read-only disk is :class:`StorageFull`."""
    for n in order:
        try:
            digests.append(blobs.put(named[n]))
        except OSError as exc:
            if exc.errno in NO_SPACE_ERRNOS:
                raise storage_full(exc, blobs.root, f"the run's file {n}") from None
            raise


def _store_run(factory: sessionmaker[Session], blobs: BlobStore, run: Run,
               named: dict[str, bytes], build: dict[str, Any]) -> StoredUpload:
    """Store one validated run (blobs, then its row); an identical upload returns the first."""
    summary = json_safe(summarize(run))
    primary = run.raw.source if run.raw.source in named else next(iter(named))
    order = [primary] + [n for n in named if n != primary]
    sha = run.sha256 or hashlib.sha256(b"".join(named[n] for n in order)).hexdigest()
    upload_key = hashlib.sha256(
        (sha + json.dumps(build, sort_keys=True, separators=(",", ":"))).encode()
    ).hexdigest()

    with factory() as session:
        existing = session.scalar(select(RunRow).where(RunRow.upload_key == upload_key))
    if existing is not None:
        _put_all(blobs, named, order, [])  # puts back bytes lost from (or damaged in) the store
        return StoredUpload(existing, created=False)

    digests: list[str] = []
    try:
        _put_all(blobs, named, order, digests)
        row = RunRow(
            id=new_id(),
            upload_key=upload_key,
            sha256=sha,
            name=run.name,
            format=run.format,
            payload_kg=run.payload_kg,
            speed_kmh=run.speed_kmh,
            n_samples=run.n_samples,
            build_options=build,
            channels_used=dict(run.channels),
            summary=summary,
            warnings=[str(w) for w in run.metadata.get("warnings", [])],
            created_at=utcnow(),
            files=[RunFileRow(position=i, name=n, sha256=d, size_bytes=len(named[n]))
                   for i, (n, d) in enumerate(zip(order, digests, strict=True))],
        )
        with factory() as session:
            session.add(row)
            try:
                session.commit()
            except OperationalError as exc:
                session.rollback()
                full = storage_full_from_db(exc, session.get_bind(), f"run {run.name}")
                if full is not None:
                    raise full from None
                raise
            except IntegrityError:
                # The same upload raced us in; theirs won and shares our blobs.
                session.rollback()
                existing = session.scalar(select(RunRow).where(RunRow.upload_key == upload_key))
                if existing is None:
                    raise
                return StoredUpload(existing, created=False)
            session.refresh(row)
        # A concurrent DELETE of another run sharing these bytes may have removed a blob between
        # our put and our commit (it could not see our row yet): put it back.
        for n, d in zip(order, digests, strict=True):
            if not blobs.exists(d):
                blobs.put(named[n])
        return StoredUpload(row, created=True)
    except BaseException:
        delete_run_blobs(factory, blobs, digests)
        raise


def delete_run_blobs(factory: sessionmaker[Session], blobs: BlobStore, digests: Sequence[str]) -> None:
    """Delete those of ``digests`` that no run references any more."""
    if not digests:
        return
    with factory() as session:
        still = set(session.scalars(select(RunFileRow.sha256).where(
            RunFileRow.sha256.in_(list(digests)))))
    for d in set(digests) - still:
        try:
            blobs.delete(d)
        except OSError:
            log.warning("could not delete blob %s", d, exc_info=True)


def delete_run(session: Session, row: RunRow) -> list[str]:
    """Delete ``row`` and its file rows (the caller commits, then deletes unreferenced blobs)."""
    digests = [f.sha256 for f in row.files]
    fit_store.forget_run(session, row.id)
    session.delete(row)
    return digests


def rebuild_run(row: RunRow, blobs: BlobStore) -> Run:
    """The :class:`Run` of a stored row, read again from its bytes.

    Raises :class:`~app.errors.RunBytesLost` naming the run, file and object when a blob is
    missing from the store or damaged there (an upload of the same bytes restores it).
    """
    files: dict[str, bytes] = {}
    for f in row.files:
        try:
            files[f.name] = blobs.get(f.sha256)
        except (OSError, DamagedBlobError) as exc:
            state = "damaged in" if isinstance(exc, DamagedBlobError) else "missing from"
            log.error("run %s: blob %s of %s is %s the store", row.id, f.sha256, f.name, state)
            names = " + ".join(g.name for g in row.files)
            where = blobs.name(f.sha256)
            raise RunBytesLost(
                f"the stored bytes of run {row.id} ({row.name}) are {state} the server's "
                f"store (file {f.name}, object {where}, sha256 {f.sha256}), not used; "
                f"upload {names} again to restore them, or delete the run "
                f"(DELETE /runs/{row.id})", run_id=row.id, file=f.name, object=where) from exc
    return _read(files, dict(row.build_options or {}))


def _quantity_of(unit: str | None) -> str | None:
    if not unit:
        return None
    for quantity in SI_UNITS:
        if quantity == "time":
            continue
        try:
            si_factor(unit, quantity)
        except (RunFormatError, ValueError):
            continue
        return quantity
    return None


def run_columns(run: Run, names: Sequence[str] | None) -> list[tuple[str, str | None, np.ndarray]]:
    """``(column, unit, values)`` for the requested channels in SI units.

    Canonical names (:data:`CANONICAL_COLUMNS`) are the run's SI channels; any other name is a raw
    channel of the file, converted to SI where the file states a unit hitchfit knows and returned
    as in the file otherwise (unit ``None``). Raises :class:`~app.errors.UnknownChannel` naming
    an unknown channel and the closest names.
    """
    if not names:
        names = [c for c, (attr, _) in CANONICAL_COLUMNS.items()
                 if getattr(run, attr) is not None]
    out: list[tuple[str, str | None, np.ndarray]] = []
    for name in names:
        if name in CANONICAL_COLUMNS:
            attr, unit = CANONICAL_COLUMNS[name]
            values = getattr(run, attr)
            if values is None:
                raise UnknownChannel(f"run {run.name!r} has no channel for {name!r} (its file "
                                     "lacks the channel for that role)", channel=name)
            out.append((name, unit, np.asarray(values, dtype=np.float64)))
            continue
        col = run.raw.column(name)
        if col is None:
            close = run.raw.closest_names(name)
            hint = f"; closest: {', '.join(close)}" if close else ""
            raise UnknownChannel(
                f"no channel {name!r} in run {run.name!r}{hint}; canonical SI channels: "
                f"{', '.join(CANONICAL_COLUMNS)}", channel=name)
        unit = run.raw.units[col]
        values = run.raw.data[:, col]
        quantity = _quantity_of(unit)
        if quantity is not None:
            values = values * si_factor(unit, quantity)
            unit = SI_UNITS[quantity]
        out.append((run.raw.names[col], unit, np.asarray(values, dtype=np.float64)))
    return out


def get_row(session: Session, run_id: str) -> RunRow:
    """The run ``run_id``; :class:`~app.errors.NotFound` if there is none."""
    row = session.get(RunRow, run_id)
    if row is None:
        raise NotFound(f"no run {run_id}; GET /runs lists the runs")
    return row


def rows_by_id(session: Session, run_ids: Sequence[str]) -> dict[str, RunRow]:
    """Those of the runs ``run_ids`` that exist, by id."""
    return {r.id: r for r in session.scalars(select(RunRow).where(RunRow.id.in_(list(run_ids))))}


def get_rows(session: Session, run_ids: Sequence[str], *,
             hint: str = "upload them first (POST /runs) or pick ids from GET /runs"
             ) -> list[RunRow]:
    """The runs ``run_ids`` in order; :class:`~app.errors.UnknownRuns` naming those that do not
    exist."""
    rows = rows_by_id(session, run_ids)
    missing = [i for i in run_ids if i not in rows]
    if missing:
        raise UnknownRuns(f"no run(s) {', '.join(missing)}; {hint}", run_ids=missing)
    return [rows[i] for i in run_ids]
