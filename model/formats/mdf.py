"""ASAM MDF (``.mf4``, ``.mdf``): measured runs from a data logger, read with :mod:`asammdf`.

A logger writes what it measures in *channel groups*, one per rate (analogue load cells at
1 kHz, CAN speed at 50 Hz, ...). Every group has a master channel, its time. A run has one time
base, so the reader puts every channel onto the time base of the hitch-force channel's group by
linear interpolation, keeps the part of it that every group covers, and says so in
:attr:`~model.run.RawRun.notes` (which :func:`model.run.build_run` turns into the run's warnings).
Which channel is the hitch force is known only once the roles are (``channel_map``), so the
:class:`~model.run.RawRun` carries a ``retime`` callable that :func:`model.run.build_run` calls
with the channel it picked; until then it is on the time base of ``Fx_H``'s group, else of the
fastest group.

Names and units are the file's: ``KingpinFx`` in ``kN``, ``VehSpd`` in ``km/h``, ``BrakeP`` in
``bar`` are converted to SI by :func:`model.run.build_run` once a ``channel_map`` names them.
Channels without a unit get VehicleSim's default unit for their role, as in a CSV.
Channels that are not numeric vectors (text, arrays, bus frames) are not channels of a run and are
left out.

Before :mod:`asammdf` sees an MDF4 file its block links are walked, so that a file cut short
(a logger switched off mid-write, a copy broken off) is refused with the block and the byte where
it ends rather than with a parser's ``struct`` error.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import struct
import xml.etree.ElementTree as ET
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from model.errors import RunFormatError
from model.run import DEFAULT_CHANNELS, UNIFORM_TOLERANCE, RawRun, first_duplicate
from model.units import si_factor

__all__ = [
    "MdfGroup",
    "MdfGroups",
    "is_mdf",
    "mdf_version",
    "parse_mdf",
    "write_mdf",
    "write_mdf_groups",
]

_MAGIC = (b"MDF     ", b"UnFinMF ")
_SYNC_TYPES = {0: "none", 1: "time", 2: "angle", 3: "distance", 4: "index"}
JITTER_LIMIT = 0.5
"""Largest relative deviation of a sample interval from the median that is regridded.

Logger clocks jitter; within this the hitch group is resampled onto a uniform grid of its mean
interval (and the run says so). A larger gap is a dropout, which is left to the time-base check of
:func:`model.run.build_run` to name rather than bridged by interpolation.
"""


def is_mdf(data: bytes) -> bool:
    """Whether ``data`` starts with an MDF identification block (``MDF     `` or ``UnFinMF ``)."""
    return data[:8] in _MAGIC


def mdf_version(data: bytes) -> str:
    """``"mdf4"`` or ``"mdf3"``, from the version in the identification block (bytes 8-16)."""
    version = data[8:16].decode("latin-1", "replace").strip()
    return "mdf3" if version.startswith(("2", "3")) else "mdf4"


MAX_DECODED_BYTES = 1 << 30
"""The most record bytes an MDF4 file's compressed data blocks may expand to (1 GiB): a real
logger file of that size is far beyond any braking run, and a small file claiming more is a
decompression bomb."""


def _check_blocks(data: bytes, source: str) -> int:
    """Walk every block an MDF4 file links to and refuse one that runs past the end of the file.

    An MDF4 block is ``##XX``, 4 reserved bytes, its length (uint64), its link count (uint64),
    then the links (uint64 offsets, 0 for none) and its data. The header block is at byte 64.

    Returns the record bytes the file's data blocks hold: a ``##DT`` block's data as stored, a
    ``##DZ`` block's as it says it expands (its ``org_data_length``), at most
    :data:`MAX_DECODED_BYTES`. No channel group can hold more records than fit in them.
    """
    size = len(data)
    if size < 64 + 24:
        raise RunFormatError(f"truncated MDF file: {size} bytes, shorter than its identification "
                             "and header blocks (88 bytes)", source=source)
    todo: list[tuple[int, str]] = [(64, "file header")]
    seen: set[int] = set()
    record_bytes = 0
    while todo:
        offset, origin = todo.pop()
        if offset in seen:
            continue
        seen.add(offset)
        if offset + 24 > size:
            raise RunFormatError(
                f"truncated MDF file: {origin} links to a block at byte {offset}, but the file "
                f"ends at byte {size}", source=source, location=f"byte {offset}")
        block_id = data[offset:offset + 4]
        if block_id[:2] != b"##":
            raise RunFormatError(
                f"damaged MDF file: {origin} links to byte {offset}, where no block starts "
                f"(found {block_id!r})", source=source, location=f"byte {offset}")
        length, n_links = struct.unpack_from("<QQ", data, offset + 8)
        name = block_id.decode("latin-1")
        if offset + length > size or 24 + 8 * n_links > length:
            raise RunFormatError(
                f"truncated MDF file: block {name} at byte {offset} is {length} bytes long and "
                f"would end at byte {offset + length}, but the file ends at byte {size}",
                source=source, location=f"byte {offset}")
        links = struct.unpack_from(f"<{n_links}Q", data, offset + 24)
        todo.extend((link, f"block {name} at byte {offset}") for link in links if link)
        body = offset + 24 + 8 * n_links
        if name in ("##DT", "##DV", "##DI"):
            record_bytes += length - 24 - 8 * n_links
        elif name == "##DZ" and body + 16 <= offset + length:
            # org_block_type (2), zip_type (1), reserved (1), zip_parameter (4), org_data_length
            record_bytes += struct.unpack_from("<Q", data, body + 8)[0]
            if record_bytes > MAX_DECODED_BYTES:
                raise RunFormatError(
                    f"the MDF file's compressed data blocks expand to more than "
                    f"{MAX_DECODED_BYTES >> 20} MiB (block DZ at byte {offset} alone claims "
                    f"{struct.unpack_from('<Q', data, body + 8)[0]} bytes): far beyond a braking "
                    "run; split the recording", source=source, location=f"byte {offset}")
    return record_bytes


# Where the lists asammdf follows to their end are linked: (link size, the header's link to the
# first data group; in a data group its next and its first channel group; in a channel group
# its next and its first channel; in a channel its next). asammdf follows them by offset,
# whatever block is found there.
_LISTS = {
    "mdf4": (8, 88, (24, 32), (24, 32), 24),
    "mdf3": (4, 68, (4, 8), (4, 8), 4),
}


def _check_lists(data: bytes, source: str) -> None:
    """Follow the lists of data groups, channel groups and channels as asammdf does, and refuse
    a link out of the file or a list that comes back on itself (asammdf would follow it for
    ever). The version is the header block's at byte 64 (``##HD`` MDF4, ``HD`` MDF3), as asammdf
    decides it."""
    size = len(data)
    head = data[64:68]
    kind = "mdf4" if head == b"##HD" else "mdf3" if head[:2] == b"HD" else None
    if kind is None:
        raise RunFormatError(f"damaged MDF file: no header block at byte 64 (found {head!r})",
                             source=source, location="byte 64")
    width, first_dg, dg_links, cg_links, cn_next = _LISTS[kind]
    fmt = "<Q" if width == 8 else "<I"

    def link(offset: int, at: int, what: str) -> int:
        if offset + at + width > size:
            raise RunFormatError(f"truncated MDF file: the {what} at byte {offset} runs past the "
                                 f"end of the file (byte {size})", source=source,
                                 location=f"byte {offset}")
        target = struct.unpack_from(fmt, data, offset + at)[0]
        if target >= size:
            raise RunFormatError(f"truncated MDF file: the {what} at byte {offset} links to byte "
                                 f"{target}, but the file ends at byte {size}", source=source,
                                 location=f"byte {offset}")
        return target

    def follow(first: int, next_at: int, what: str) -> list[int]:
        seen: dict[int, None] = {}
        at = first
        while at:
            if at in seen:
                raise RunFormatError(f"damaged MDF file: the list of {what}s loops back to the "
                                     f"block at byte {at}", source=source, location=f"byte {at}")
            seen[at] = None
            at = link(at, next_at, what)
        return list(seen)

    for dg in follow(link(0, first_dg, "file header"), dg_links[0], "data group"):
        for cg in follow(link(dg, dg_links[1], "data group"), cg_links[0], "channel group"):
            follow(link(cg, cg_links[1], "channel group"), cn_next, "channel")



def _plain(text: str | None) -> str:
    """A comment as text: MDF4 comments may be XML (``<HDcomment><TX>...</TX>``)."""
    text = (text or "").strip()
    if text.startswith("<"):
        try:
            root = ET.fromstring(text.split("\n<")[0] if text.count("<?xml") > 1 else text)
        except ET.ParseError:
            return ""
        tx = root.find(".//TX") if root.tag != "TX" else root
        text = (tx.text or "") if tx is not None else ""
    return text.strip().splitlines()[0].strip() if text.strip() else ""


@dataclass(frozen=True, eq=False)
class MdfGroup:
    """One channel group as read (or to be written): its own time base and its channels.

    Attributes
    ----------
    time_s
        ``(n,)`` the group's master channel in seconds.
    names, units
        Channel names and units (``None`` where the file gives none), in file order.
    data
        ``(n, len(names))`` float64.
    index
        The group's number in the file (0-based), for messages.
    comment
        The group's comment in the file, if any (loggers name groups by bus or rate).
    """

    time_s: np.ndarray
    names: tuple[str, ...]
    units: tuple[str | None, ...]
    data: np.ndarray
    index: int = 0
    comment: str = ""

    @property
    def label(self) -> str:
        return f"channel group {self.index}" + (f" {self.comment!r}" if self.comment else "")

    @property
    def interval_s(self) -> float:
        return float(np.median(np.diff(self.time_s))) if self.time_s.shape[0] > 1 else float("inf")


def _rate(interval_s: float) -> str:
    return f"{1.0 / interval_s:.4g} Hz" if np.isfinite(interval_s) and interval_s > 0 else "one sample"


@dataclass(frozen=True, eq=False)
class MdfGroups:
    """The channel groups of one file; :meth:`on_time_base` makes a run of them on one time base.

    A :class:`~model.run.RawRun` read from a file with several groups carries this as its
    ``retime``: :func:`model.run.build_run` calls it with the hitch-force channel's name.
    """

    source: str
    format: str
    groups: tuple[MdfGroup, ...]
    title: str = ""
    sha256: str = ""

    def __call__(self, channel: str) -> RawRun:
        return self.on_time_base(channel)

    def _group_of(self, channel: str) -> MdfGroup | None:
        for exact in (True, False):
            for group in self.groups:
                for name in group.names:
                    if name == channel if exact else name.lower() == channel.lower():
                        return group
        return None

    def on_time_base(self, channel: str | None) -> RawRun:
        """Every channel on the time base of ``channel``'s group (the fastest group if absent).

        Raises
        ------
        RunFormatError
            Groups that share no time span, or a group whose time does not increase.
        """
        target = self._group_of(channel) if channel else None
        why = f"of {channel!r}" if target is not None else "of the fastest group"
        if target is None:
            target = min(self.groups, key=lambda g: (g.interval_s, -len(g.names), g.index))
        notes: list[str] = []
        t = target.time_s
        keep = np.ones(t.shape[0], dtype=bool)
        if len(self.groups) > 1:
            start = max(float(g.time_s[0]) for g in self.groups)
            stop = min(float(g.time_s[-1]) for g in self.groups)
            keep = (t >= start - 1e-9) & (t <= stop + 1e-9)
            if keep.sum() < 2:
                spans = ", ".join(f"{g.label} {g.time_s[0]:g}-{g.time_s[-1]:g} s" for g in self.groups)
                raise RunFormatError(f"the channel groups share no time span ({spans}): they "
                                     "cannot be put on one time base", source=self.source)
            if not keep.all():
                notes.append(
                    f"{int((~keep).sum())} samples of {target.label} outside {start:g}-{stop:g} s "
                    "were dropped: not every channel group covers them")
            t = t[keep]
        t, regridded = _uniform(t, target, self.source)
        if regridded:
            notes.append(
                f"the time of {target.label} jitters by up to {regridded:.1%} of its "
                f"{target.interval_s:g} s interval; every channel was resampled onto a uniform "
                f"grid of its mean interval {float(t[1] - t[0]):g} s by linear interpolation")
        columns: list[np.ndarray] = []
        names: list[str] = []
        units: list[str | None] = []
        for group in self.groups:
            if group is target and not regridded:
                values = group.data if keep.all() else group.data[keep]
            else:
                _check_increasing(group, self.source)
                values = np.column_stack([np.interp(t, group.time_s, group.data[:, j])
                                          for j in range(len(group.names))])
                if group is not target:
                    notes.append(
                        f"{', '.join(group.names)} ({group.label}, {_rate(group.interval_s)}) "
                        f"resampled onto the {_rate(target.interval_s)} time base {why} "
                        f"({target.label}) by linear interpolation")
            columns.append(values)
            names += group.names
            units += group.units
        return RawRun(
            source=self.source,
            format=self.format,
            names=tuple(names),
            units=tuple(units),
            data=np.ascontiguousarray(np.column_stack(columns), dtype=np.float64),
            time_s=np.ascontiguousarray(t, dtype=np.float64),
            title=self.title,
            sha256=self.sha256,
            notes=tuple(notes),
            retime=self if len(self.groups) > 1 else None,
        )


def _check_increasing(group: MdfGroup, source: str) -> None:
    dt = np.diff(group.time_s)
    if np.any(dt <= 0):
        bad = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise RunFormatError(
            f"time of {group.label} does not increase ({float(group.time_s[bad - 1])!r} then "
            f"{float(group.time_s[bad])!r} s): it cannot be interpolated", source=source,
            location=f"{group.label}, sample {bad}")


def _uniform(t: np.ndarray, group: MdfGroup, source: str) -> tuple[np.ndarray, float]:
    """``t``, or a uniform grid of its median interval when it jitters within :data:`JITTER_LIMIT`.

    Returns the time base and the largest relative deviation regridded (0 when none was).
    """
    if t.shape[0] < 3:
        return t, 0.0
    dt = np.diff(t)
    if np.any(dt <= 0):
        _check_increasing(group, source)
    med = float(np.median(dt))
    dev = float(np.max(np.abs(dt - med))) / med
    if dev <= UNIFORM_TOLERANCE or dev > JITTER_LIMIT:
        return t, 0.0
    # the mean interval, not the median: jitter averages out over the run, the logger's rate remains
    return np.linspace(t[0], t[-1], t.shape[0]), dev


def parse_mdf(data: bytes, source: str) -> RawRun:
    """Read an MDF4 (or MDF3) file into a run on one time base.

    Parameters
    ----------
    data
        The file's bytes.
    source
        File name for messages.

    Raises
    ------
    RunFormatError
        A truncated or damaged file, a channel group with channels but no time channel (or a
        master channel that is not time), no numeric channel at all, two channels of one name,
        channel groups that share no time span.
    """
    from asammdf import MDF  # imported here: it is large, and only MDF files need it

    fmt = mdf_version(data)
    # An MDF3 file's data are stored as they are: no group can hold more bytes than the file.
    record_bytes = _check_blocks(data, source) if fmt == "mdf4" else len(data)
    _check_lists(data, source)
    try:
        mdf = MDF(io.BytesIO(data))
    except Exception as exc:  # asammdf raises struct.error, MdfException, ... for damaged files
        raise RunFormatError(f"cannot read the MDF file ({type(exc).__name__}: {exc}); it may be "
                             "truncated or damaged", source=source) from None
    try:
        groups, title = _read_groups(mdf, source, record_bytes)
    except RunFormatError:
        raise
    except Exception as exc:  # asammdf's own errors on a damaged file whose blocks all link up
        raise RunFormatError(f"cannot read the MDF file's channels ({type(exc).__name__}: "
                             f"{str(exc)[:200]}); it may be damaged", source=source) from None
    finally:
        with contextlib.suppress(Exception):  # a half-built reader cannot always close
            mdf.close()
    names = [n for g in groups for n in g.names]
    twice = first_duplicate(names)  # case matters, as in the other formats (Vx and vx are two)
    if twice is not None:
        i, j = twice
        where = [g.label for g in groups if names[i] in g.names or names[j] in g.names]
        raise RunFormatError(
            f"two channels named {names[j]!r} ({' and '.join(dict.fromkeys(where))}): each "
            "channel needs a name of its own (rename one in the logger's setup)",
            source=source, location=f"channel {names[j]!r}")
    base = MdfGroups(source=source, format=fmt, groups=tuple(groups), title=title,
                     sha256=hashlib.sha256(data).hexdigest())
    return base.on_time_base(DEFAULT_CHANNELS["hitch_fx"])


def _read_groups(mdf, source: str, record_bytes: int) -> tuple[list[MdfGroup], str]:
    groups: list[MdfGroup] = []
    for gi, group in enumerate(mdf.groups):
        cg = group.channel_group
        cycles = int(getattr(cg, "cycles_nr", 0) or 0)
        comment = _plain(getattr(cg, "comment", ""))
        label = f"channel group {gi}" + (f" {comment!r}" if comment else "")
        master_index = mdf.masters_db.get(gi)
        others = [ci for ci in range(len(group.channels)) if ci != master_index]
        if cycles == 0 or not others:
            continue
        size = (int(getattr(cg, "samples_byte_nr", 0) or 0)
                + int(getattr(cg, "invalidation_bytes_nr", 0) or 0))
        # Checked before asammdf allocates the group's arrays from its cycle count.
        if cycles * max(size, 1) > record_bytes:
            raise RunFormatError(
                f"the group claims {cycles} records of {size} bytes ({cycles * size} bytes), but "
                f"the file's data blocks hold {record_bytes} bytes: its cycle count is damaged",
                source=source, location=label)
        signals = mdf.select([(None, gi, ci) for ci in others], validate=True)
        numeric = [s for s in signals if s.samples.ndim == 1 and s.samples.dtype.kind in "biuf"]
        if not numeric:
            continue
        if master_index is None:
            listed = ", ".join(s.name for s in numeric[:6])
            raise RunFormatError(
                f"no time channel (no master channel) in this group: its channels {listed} have "
                "no time base; log them with a time master", source=source, location=label)
        master = group.channels[master_index]
        sync = getattr(master, "sync_type", 1)
        if sync != 1:
            raise RunFormatError(
                f"the group's master channel {master.name!r} is {_SYNC_TYPES.get(sync, sync)}, "
                "not time; a run needs its channels against time", source=source, location=label)
        time_unit = (getattr(master, "unit", "") or "").strip()
        time_s = np.asarray(numeric[0].timestamps, dtype=np.float64)
        if time_unit:
            time_s = time_s * si_factor(time_unit, "time", source=source,
                                        channel=f"{master.name} ({label})")
        groups.append(MdfGroup(
            time_s=time_s,
            names=tuple(s.name for s in numeric),
            units=tuple((s.unit or "").strip() or None for s in numeric),
            data=np.column_stack([np.asarray(s.samples, dtype=np.float64) for s in numeric]),
            index=gi,
            comment=comment,
        ))
    if not groups:
        raise RunFormatError("no numeric channels with samples in any channel group",
                             source=source)
    return groups, _plain(getattr(mdf.header, "description", ""))


_EPOCH = datetime(2000, 1, 1, tzinfo=UTC)


def write_mdf_groups(groups: Sequence[MdfGroup], path: str | Path, *, title: str = "",
                     version: str = "4.10") -> list[Path]:
    """Write channel groups, each with its own time master, as an MDF file; returns ``[path]``.

    For tests and examples: loggers write the files this reader is for.
    """
    from asammdf import MDF, Signal

    path = Path(path)
    mdf = MDF(version=version)
    try:
        if title:
            mdf.header.comment = title
        for group in groups:
            data = np.asarray(group.data, dtype=np.float64)
            time_s = np.asarray(group.time_s, dtype=np.float64)
            signals = [Signal(samples=np.ascontiguousarray(data[:, j]), timestamps=time_s,
                              name=name, unit=unit or "")
                       for j, (name, unit) in enumerate(zip(group.names, group.units, strict=True))]
            mdf.append(signals, comment=group.comment)
        # Fixed times in the header and the history block: the same run writes the same bytes
        # (hitchfit's other writers do too; the property tests mutate files byte by byte).
        mdf.header.start_time = _EPOCH
        if version >= "4.00":
            from asammdf.blocks.v4_blocks import FileHistory

            history = FileHistory()
            history.abs_time = 0
            history.comment = "<FHcomment><TX>created</TX><tool_id>hitchfit</tool_id></FHcomment>"
            mdf.file_history.append(history)
            mdf.save(path, overwrite=True, add_history_block=False)
        else:
            mdf.save(path, overwrite=True)
    finally:
        mdf.close()
    return [path]


def write_mdf(raw: RawRun, path: str | Path, *, rename: Mapping[str, str] | None = None) -> list[Path]:
    """Write ``raw`` as an MDF4 file of one channel group (its channels, units and title)."""
    rename = dict(rename or {})
    group = MdfGroup(time_s=raw.time_s, names=tuple(rename.get(n, n) for n in raw.names),
                     units=raw.units, data=raw.data)
    return write_mdf_groups([group], path, title=raw.title)
