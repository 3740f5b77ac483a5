"""A ``.zip`` of run files: a TruckSim/CarSim ``Results`` folder, or any tree of runs, in one go.

TruckSim keeps each run in ``Results/Run_<uuid>/`` (``LastRun.vs`` + ``.vsb``, or ``.erd`` +
``.bin``, or a ``.csv``, with the run's title in the header) next to files that are not runs
(``.par``, logs, pictures). :func:`read_zip` reads every run in such a tree with the readers of
:mod:`model.formats.detect` and lists what it could not use, with why.

Safety comes first, and for the whole zip: before any member is decompressed, a member with an
absolute path, a ``..`` component or a link is refused (:class:`UnsafeZipError`), and so is a
zip over a limit of :class:`ZipLimits` (:class:`ZipLimitError`): the member count, the total
uncompressed size and the compression ratio, as the zip's directory declares them and, while
decompressing, as the bytes really come out (a forged directory does not get past). A member
that is not a run, or a run that cannot be read, is only *skipped*; a zip inside the zip is
skipped, not opened.

Names: the run's title in its header, else its folder's name (``Run_<uuid>``), else (a run at the
top of the zip) its file's stem. Two runs of one name get the folder's short id appended
(the first 8 characters of the uuid in ``Run_<uuid>``, else the folder's name). Payload and
speed: the caller's (they apply to every run), else a ``manifest.json`` in the zip (entries
keyed by paths inside the zip, or relative to the manifest's folder, as ``hitchfit generate``
writes them), else the thesis-style name ``BRmmsss`` in the name, file name or title.
"""

from __future__ import annotations

import io
import json
import math
import re
import stat
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

from model.errors import RunFormatError
from model.formats.detect import _kind, read_raw_files
from model.run import Run, build_run

__all__ = [
    "ZipContents",
    "ZipLimitError",
    "ZipLimits",
    "ZipRefusedError",
    "ZipRun",
    "UnsafeZipError",
    "is_zip",
    "read_zip",
]

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")  # a member first, or an empty archive
_SIBLING = {"erd": ".bin", "vs": ".vsb"}
_CHUNK = 1 << 20
_RUN_FOLDER = re.compile(r"^Run_([0-9A-Fa-f]{8})[0-9A-Fa-f-]*$")
MANIFEST = "manifest.json"


class ZipRefusedError(RunFormatError):
    """The zip as a whole is refused: nothing in it is to be stored."""


class UnsafeZipError(ZipRefusedError):
    """A member whose path or type could write outside the folder it is unpacked into (the service
    answers 422): an absolute path, a ``..`` component, or a symbolic link."""


class ZipLimitError(ZipRefusedError):
    """The zip is over one of :class:`ZipLimits` (the service answers 413).

    Attributes
    ----------
    limit
        Which limit: ``"members"``, ``"unzipped_bytes"`` or ``"ratio"``.
    allowed, found
        The limit and what the zip has (a count, bytes, or a ratio).
    """

    def __init__(self, message: str, *, limit: str, allowed: float, found: float,
                 source: str | None = None, location: str | None = None):
        super().__init__(message, source=source, location=location)
        self.limit, self.allowed, self.found = limit, allowed, found


@dataclass(frozen=True)
class ZipLimits:
    """What one zip may hold.

    Attributes
    ----------
    max_members
        Entries in the zip (folders included): a batch of a hundred TruckSim runs with their
        ``.par`` files and logs is well under the default 5000.
    max_unzipped_bytes
        Total uncompressed size (default 512 MiB: a hundred 20 s runs of 500 channels at 1 kHz in
        float32 are 4 GB, but such batches are exceptional; the service makes it a setting).
    max_ratio
        Largest uncompressed/compressed ratio of a member bigger than ``ratio_floor_bytes``.
        Run files compress 2-10 times (float32 noise, printed numbers); a zip bomb compresses
        thousands of times.
    ratio_floor_bytes
        Members smaller than this are not held to ``max_ratio`` (a 20 kB ``.par`` of blanks may
        compress 200 times, and costs nothing).
    """

    max_members: int = 5000
    max_unzipped_bytes: int = 512 << 20
    max_ratio: float = 100.0
    ratio_floor_bytes: int = 1 << 20


@dataclass(frozen=True, eq=False)
class ZipRun:
    """One run of the zip.

    Attributes
    ----------
    run
        The run, read and built.
    files
        Its member paths in the zip -> bytes (one file, or a header and its data file, header
        first), for storing.
    build
        The :func:`model.run.build_run` keywords it was built with (``name``, ``payload_kg``,
        ``speed_kmh``, ``channel_map`` where set), so that it can be built again from ``files``.
    """

    run: Run
    files: dict[str, bytes]
    build: dict[str, Any]


@dataclass(frozen=True, eq=False)
class ZipContents:
    """What :func:`read_zip` found: the runs, and the members it skipped with the reason."""

    runs: list[ZipRun] = field(default_factory=list)
    skipped: list[dict[str, str]] = field(default_factory=list)


def is_zip(data: bytes) -> bool:
    """Whether ``data`` starts like a zip archive."""
    return data[:4] in _ZIP_MAGIC


def _unsafe_reason(info: zipfile.ZipInfo) -> str | None:
    name = info.filename
    posix = name.replace("\\", "/")
    if posix.startswith("/") or re.match(r"^[A-Za-z]:", posix):
        return "an absolute path"
    if ".." in posix.split("/"):
        return "a '..' component, which would climb out of the folder it is unpacked into"
    if stat.S_ISLNK(info.external_attr >> 16):
        return "a symbolic link"
    return None


def _check(zf: zipfile.ZipFile, limits: ZipLimits, source: str) -> list[zipfile.ZipInfo]:
    infos = zf.infolist()
    if len(infos) > limits.max_members:
        raise ZipLimitError(
            f"the zip has {len(infos)} members; at most {limits.max_members} are accepted "
            "(limit: member count)", limit="members", allowed=limits.max_members,
            found=len(infos), source=source)
    for info in infos:
        why = _unsafe_reason(info)
        if why:
            raise UnsafeZipError(f"member {info.filename!r} has {why}; nothing in the zip was "
                                 "read", source=source, location=f"member {info.filename!r}")
    total = sum(i.file_size for i in infos)
    if total > limits.max_unzipped_bytes:
        raise _size_error(total, limits, source)
    for info in infos:
        _check_ratio(info, info.file_size, limits, source)
    return infos


def _size_error(total: int, limits: ZipLimits, source: str) -> ZipLimitError:
    return ZipLimitError(
        f"the zip unpacks to {_mb(total)} or more; at most {_mb(limits.max_unzipped_bytes)} are "
        "accepted (limit: total uncompressed size)", limit="unzipped_bytes",
        allowed=limits.max_unzipped_bytes, found=total, source=source)


def _check_ratio(info: zipfile.ZipInfo, size: int, limits: ZipLimits, source: str) -> None:
    if size < limits.ratio_floor_bytes:
        return
    ratio = size / max(info.compress_size, 1)
    if ratio > limits.max_ratio:
        raise ZipLimitError(
            f"member {info.filename!r} unpacks to {ratio:.0f} times its compressed size; at most "
            f"{limits.max_ratio:g} times is accepted (limit: compression ratio)", limit="ratio",
            allowed=limits.max_ratio, found=ratio, source=source,
            location=f"member {info.filename!r}")


def _mb(n: float) -> str:
    return f"{n / (1 << 20):.1f} MiB"


def _extract(zf: zipfile.ZipFile, infos: list[zipfile.ZipInfo], limits: ZipLimits,
             source: str) -> tuple[dict[str, bytes], list[dict[str, str]]]:
    """Every file member's bytes, counted as they come out (the directory's sizes may lie)."""
    members: dict[str, bytes] = {}
    skipped: list[dict[str, str]] = []
    total = 0
    for info in infos:
        if info.is_dir():
            continue
        if info.flag_bits & 0x1:
            skipped.append({"member": info.filename, "reason": "encrypted; hitchfit reads no "
                            "passwords: zip the runs without one"})
            continue
        chunks = []
        size = 0
        try:
            with zf.open(info) as fh:
                while chunk := fh.read(_CHUNK):
                    size += len(chunk)
                    total += len(chunk)
                    if total > limits.max_unzipped_bytes:
                        raise _size_error(total, limits, source)
                    _check_ratio(info, size, limits, source)
                    chunks.append(chunk)
        except (zipfile.BadZipFile, EOFError, OSError, NotImplementedError,
                RuntimeError, ValueError) as exc:
            if isinstance(exc, ZipRefusedError):
                raise
            skipped.append({"member": info.filename,
                            "reason": f"cannot be unpacked ({type(exc).__name__}: {exc})"})
            continue
        members[info.filename] = b"".join(chunks)
    return members, skipped


def _number(value: Any, key: str, where: str, source: str) -> float:
    try:
        number = float(value) if not isinstance(value, bool) else math.nan
    except (TypeError, ValueError):
        number = math.nan
    if not math.isfinite(number):
        raise RunFormatError(f"{key} is {value!r}; expected a finite number", source=source,
                             location=where)
    return number


def _manifests(members: Mapping[str, bytes], skipped: list[dict[str, str]]) -> dict[str, dict]:
    """Zip path of a run file -> ``{payload_kg, speed_kmh}`` from every ``manifest.json``."""
    table: dict[str, dict] = {}
    for path, data in members.items():
        if PurePosixPath(path).name.lower() != MANIFEST:
            continue
        folder = PurePosixPath(path).parent
        try:
            doc = json.loads(data.decode("utf-8"))
            runs = doc.get("runs") if isinstance(doc, dict) else None
            if not isinstance(runs, list):
                raise RunFormatError("no 'runs' list", source=path)
            for index, entry in enumerate(runs):
                if not isinstance(entry, dict):
                    continue
                values = {k: _number(entry[k], k, f"runs[{index}]", path)
                          for k in ("payload_kg", "speed_kmh") if entry.get(k) is not None}
                for file in [entry.get("file"), *(entry.get("files") or [])]:
                    if isinstance(file, str):
                        table.setdefault(file, values)
                        table.setdefault(str(folder / file), values)
        except (UnicodeDecodeError, json.JSONDecodeError, RunFormatError) as exc:
            reason = _reason(exc) if isinstance(exc, RunFormatError) else f"not valid JSON ({exc})"
            skipped.append({"member": path, "reason": f"manifest ignored: {reason}"})
    return table


def _short_id(folder: PurePosixPath) -> str:
    m = _RUN_FOLDER.match(folder.name)
    return m.group(1) if m else folder.name


def read_zip(
    data: bytes | str | Path,
    *,
    source: str | None = None,
    limits: ZipLimits = ZipLimits(),  # noqa: B008 - frozen, so a shared default is safe
    payload_kg: float | None = None,
    speed_kmh: float | None = None,
    channel_map: Mapping[str, str] | None = None,
) -> ZipContents:
    """Every run in a zip of run files, and what was skipped.

    Parameters
    ----------
    data
        The zip's bytes, or its path.
    source
        Name for messages (default the path's name, else ``"upload.zip"``).
    limits
        :class:`ZipLimits`.
    payload_kg, speed_kmh, channel_map
        Apply to every run (they win over a manifest and the thesis-style name).

    Returns
    -------
    ZipContents
        The runs in member order; ``skipped`` lists ``{"member", "reason"}`` for members that are
        not runs (``.par`` files, pictures, a zip inside the zip, a data file without its
        header) and runs that could not be read (the reader's message).

    Raises
    ------
    UnsafeZipError
        A member with an absolute path, ``..`` or a link (nothing is read).
    ZipLimitError
        Over a limit (nothing is returned).
    RunFormatError
        Not a zip at all, or a damaged one.
    """
    if isinstance(data, str | Path):
        source = source or Path(data).name
        data = Path(data).read_bytes()
    source = source or "upload.zip"
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except (zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise RunFormatError(f"not a readable zip file ({exc})", source=source) from None
    with zf:
        infos = _check(zf, limits, source)
        members, skipped = _extract(zf, infos, limits, source)
    manifest = _manifests(members, skipped)
    used: set[str] = set()
    found: list[tuple[str, dict[str, bytes], str]] = []  # (primary member, its files, kind)
    lowered = {p.lower(): p for p in members}
    for path, blob in members.items():
        if path in used:
            continue
        name = PurePosixPath(path).name
        if name.lower() == MANIFEST:
            continue
        if is_zip(blob) or name.lower().endswith(".zip"):
            skipped.append({"member": path, "reason": "a zip inside the zip is not opened: zip "
                            "the run files themselves"})
            continue
        kind = _kind(blob) if blob and not blob.isspace() else None
        if kind in ("vsb", None):
            continue  # data files are taken with their header; the rest is reported below
        files = {path: blob}
        if kind in _SIBLING:
            want = PurePosixPath(path).with_suffix(_SIBLING[kind])
            sibling = lowered.get(str(want).lower())
            if sibling is None:
                skipped.append({"member": path, "reason": f"its data file {want.name!r} is not "
                                "in the zip beside it"})
                used.add(path)
                continue
            files[sibling] = members[sibling]
            used.add(sibling)
        used.add(path)
        found.append((path, files, kind))
    for path, blob in members.items():
        if path in used or PurePosixPath(path).name.lower() == MANIFEST:
            continue
        if any(s["member"] == path for s in skipped):
            continue
        skipped.append({"member": path, "reason": _not_a_run(path, blob, lowered)})

    runs: list[ZipRun] = []
    names: dict[str, int] = {}
    for path, files, _ in found:
        folder = PurePosixPath(path).parent
        try:
            raw = read_raw_files(files)
        except RunFormatError as exc:
            skipped.append({"member": path, "reason": _reason(exc)})
            continue
        base = raw.title.strip() or (folder.name if str(folder) != "." else PurePosixPath(path).stem)
        build: dict[str, Any] = {"name": base}
        build.update(manifest.get(path, {}))
        if payload_kg is not None:
            build["payload_kg"] = float(payload_kg)
        if speed_kmh is not None:
            build["speed_kmh"] = float(speed_kmh)
        if channel_map:
            build["channel_map"] = dict(channel_map)
        try:
            run = build_run(raw, **build)
        except RunFormatError as exc:
            skipped.append({"member": path, "reason": _reason(exc)})
            continue
        runs.append(ZipRun(run=run, files=files, build=build))
        names[base] = names.get(base, 0) + 1
    _unique_names(runs, names)
    return ZipContents(runs=runs, skipped=skipped)


def _reason(exc: RunFormatError) -> str:
    # the member names the file; the line, record or channel is still worth saying
    return f"{exc.location}: {exc.message}" if exc.location else exc.message


def _not_a_run(path: str, blob: bytes, lowered: Mapping[str, str]) -> str:
    name = PurePosixPath(path).name.lower()
    if not blob:
        return "empty file (0 bytes)"
    if name.endswith((".bin", ".vsb")):
        header = str(PurePosixPath(path).with_suffix(".erd" if name.endswith(".bin") else ".vs"))
        if header.lower() not in lowered:
            return f"a data file without its header {PurePosixPath(header).name!r}"
        return "a data file whose header could not be read"
    try:
        read_raw_files({PurePosixPath(path).name: blob})
    except RunFormatError as exc:
        return f"not a run: {_reason(exc)}"
    return "not a run"


def _unique_names(runs: list[ZipRun], counts: Mapping[str, int]) -> None:
    taken: set[str] = {zr.build["name"] for zr in runs if counts[zr.build["name"]] == 1}
    for i, zr in enumerate(runs):
        base = zr.build["name"]
        if counts[base] == 1:
            continue
        folder = PurePosixPath(next(iter(zr.files))).parent
        candidate = f"{base} {_short_id(folder)}" if str(folder) != "." else base
        k = 2
        unique = candidate
        while unique in taken:
            unique, k = f"{candidate}-{k}", k + 1
        taken.add(unique)
        build = {**zr.build, "name": unique}
        runs[i] = ZipRun(run=zr.run.replace(name=unique), files=zr.files, build=build)
