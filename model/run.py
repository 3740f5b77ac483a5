"""The run: one braking test as canonical SI channels, every raw channel, and metadata.

A reader (``model.formats``) turns bytes into a :class:`RawRun`: channel names, units as the file
states them (or ``None``), and a float64 data matrix. :func:`build_run` turns that into a
:class:`Run` by mapping *roles* (speed, hitch force, brake, ...) onto channels, converting units and
validating what is used. Everything downstream works on :class:`Run` only.
"""

from __future__ import annotations

import dataclasses
import difflib
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.plausibility import check_plausible, check_time_plausible
from model.units import G0, SI_UNITS, VEHICLESIM_DEFAULTS, to_si

__all__ = [
    "DEFAULT_CHANNELS",
    "G0",
    "MIN_SAMPLES",
    "ROLE_QUANTITIES",
    "RawRun",
    "Run",
    "RunFormatError",
    "build_run",
    "first_duplicate",
    "parse_thesis_name",
    "run_from_arrays",
]

ROLE_QUANTITIES: dict[str, str] = {
    "speed": "speed",
    "accel": "acceleration",
    "hitch_fx": "force",
    "hitch_fz": "force",
    "brake": "pressure",
    "station": "length",
    "trailer_speed": "speed",
    "trailer_accel": "acceleration",
    "tyre_fx": "force",
}
"""Each role a channel can play, and the physical quantity its units must be of."""

DEFAULT_CHANNELS: dict[str, str] = {
    "speed": "Vx",
    "accel": "Ax",
    "hitch_fx": "Fx_H",
    "hitch_fz": "Fz_H",
    "brake": "Pbk_Con",
    "station": "Station",
    "trailer_speed": "Vx_2",
    "trailer_accel": "Ax_2",
}
"""TruckSim's channel for each role; a caller's ``channel_map`` overrides any of them."""

TRACTOR_AXLES = (1, 2)
"""Axles of the tractor (unit 1) whose tyre forces make the ``tyre_fx`` role. TruckSim numbers
axles through the whole combination, so axle 3 on is the semitrailer's and never counted; a
tractor with a third axle names its channels with ``channel_map``."""

TYRE_FX_DEFAULT = "+".join(f"Fx_{side}{axle}" for axle in TRACTOR_AXLES for side in "LR")
"""The ``tyre_fx`` role by default: the tractor's wheels summed (duals ``Fx_L2i`` + ``Fx_L2o``
where a wheel has no channel of its own, the axle's ``Fx_A2`` where neither is there). A
``channel_map`` entry names one channel or several joined by ``+``."""

CHECK_ONLY_ROLES = frozenset({"station"})
"""Roles no model reads: they only cross-check others, so NaN in them does not reject a run."""

STATION_TOLERANCE = 0.05
"""Largest relative gap between the distance integrated from speed and the Station channel's."""

MIN_SAMPLES = 10
"""Fewer samples than this cannot support a fit of six coefficients with any confidence."""

UNIFORM_TOLERANCE = 0.01
"""Largest relative deviation of a sample interval from the median interval."""

BRAKE_ONSET_FRACTION = 0.05
"""Brake onset: first sample whose brake signal exceeds this fraction of the run's peak."""

_THESIS_NAME = re.compile(r"BR(\d{2})(\d{3})(?!\d)", re.IGNORECASE)


@dataclass(frozen=True, eq=False)
class RawRun:
    """What a reader found in a file, before any interpretation.

    Attributes
    ----------
    source
        File name used in messages (the primary file: ``.csv``, ``.erd``, ``.vs``, ``.mat``).
    format
        ``"csv-native"``, ``"csv-converted"``, ``"erd"``, ``"vs32"``, ``"vs64"``, ``"mat"``,
        ``"mdf4"`` or ``"mdf3"``.
    names
        Channel short names in column order, without the time channel; unique (readers refuse a
        file that names two channels alike, see :func:`first_duplicate`).
    units
        Units as the file states them, ``None`` where the format carries none (CSV).
    data
        ``(n_samples, n_channels)`` float64, column ``j`` is channel ``names[j]``.
    time_s
        ``(n_samples,)`` sample times in seconds.
    title
        The run's title where the format has one (ERD ``TITLE``, VS ``Title``), else ``""``.
    sha256
        Hex digest of the source bytes (all files of a pair, primary first).
    long_names
        Long names where the format has them, else ``None``.
    aliases
        Per channel, other names the file gives it (ERD ``SHORTNAM`` where ``NAME`` differs, VS
        ``Name Aliases`` after the first), else ``None``. :meth:`column` finds a channel by them too.
    notes
        What the reader changed on the way in (channels resampled onto another time base, say);
        :func:`build_run` starts the run's warnings with them.
    retime
        For a file with several time bases (MDF): the same run on the time base of the named
        channel; :func:`build_run` calls it with the hitch-force channel. ``None`` otherwise.
    """

    source: str
    format: str
    names: tuple[str, ...]
    units: tuple[str | None, ...]
    data: np.ndarray
    time_s: np.ndarray
    title: str = ""
    sha256: str = ""
    long_names: tuple[str, ...] | None = None
    aliases: tuple[tuple[str, ...], ...] | None = None
    notes: tuple[str, ...] = ()
    retime: Callable[[str], RawRun] | None = None

    def column(self, name: str) -> int | None:
        """Column index of channel ``name``: exact name, then exact alias, then case-insensitive name."""
        try:
            return self.names.index(name)
        except ValueError:
            pass
        if self.aliases is not None:
            for j, alias in enumerate(self.aliases):
                if name in alias:
                    return j
        lowered = [n.lower() for n in self.names]
        return lowered.index(name.lower()) if name.lower() in lowered else None

    def closest_names(self, name: str, n: int = 5) -> list[str]:
        """Channel names of this file that look most like ``name``, for error messages."""
        close = difflib.get_close_matches(name, self.names, n=n, cutoff=0.5)
        if len(close) < n:
            stem = name.split("_")[0].lower()
            close += [c for c in self.names if c.lower().startswith(stem) and c not in close]
        return close[:n]


@dataclass(frozen=True, eq=False)
class Run:
    """One run in SI units.

    Canonical channels are ``None`` where the file has no channel for the role; fitting asks for
    them with :meth:`require`, which raises a clear error naming the missing channel.

    Attributes
    ----------
    name
        Run name: the caller's, else the file's stem.
    time_s
        Sample times (s).
    speed_mps, accel_mps2, displacement_m
        Tractor speed (m/s), acceleration (m/s^2, from ``Ax`` or differentiated speed, see
        ``metadata["accel_source"]``) and displacement since the first sample (m, trapezoid
        integral of speed).
    hitch_fx_N, hitch_fz_N
        Longitudinal and vertical force from the tractor on the semitrailer (N).
    brake_MPa
        The brake signal (MPa; TruckSim ``Pbk_Con`` by default).
    trailer_speed_mps, trailer_accel_mps2
        Semitrailer speed and acceleration where the file has them.
    tyre_fx_N
        Sum of the tractor's tyre longitudinal forces (N, positive forward) where the file has
        them (``channels["tyre_fx"]`` names the channels summed, joined by ``+``).
    payload_kg, speed_kmh
        Load case and initial speed: from the caller, else the thesis name ``BRmmsss``, else
        (speed only) the speed channel at brake onset.
    raw
        The file's channels as read.
    channels
        Role -> channel name actually used.
    metadata
        Provenance: ``accel_source``, ``payload_source``, ``speed_source``,
        ``speed_kmh_from_channel``, ``brake_onset_s``, ``warnings`` (list of str).
    """

    name: str
    time_s: np.ndarray
    raw: RawRun
    channels: dict[str, str]
    speed_mps: np.ndarray | None = None
    accel_mps2: np.ndarray | None = None
    displacement_m: np.ndarray | None = None
    hitch_fx_N: np.ndarray | None = None
    hitch_fz_N: np.ndarray | None = None
    brake_MPa: np.ndarray | None = None
    trailer_speed_mps: np.ndarray | None = None
    trailer_accel_mps2: np.ndarray | None = None
    tyre_fx_N: np.ndarray | None = None
    payload_kg: float | None = None
    speed_kmh: float | None = None
    metadata: dict[str, Any] = field(default_factory=dict)

    _ROLE_FIELDS = {
        "speed": "speed_mps",
        "accel": "accel_mps2",
        "hitch_fx": "hitch_fx_N",
        "hitch_fz": "hitch_fz_N",
        "brake": "brake_MPa",
        "trailer_speed": "trailer_speed_mps",
        "trailer_accel": "trailer_accel_mps2",
        "displacement": "displacement_m",
        "tyre_fx": "tyre_fx_N",
    }

    @property
    def n_samples(self) -> int:
        return int(self.time_s.shape[0])

    @property
    def dt_s(self) -> float:
        if self.n_samples < 2:
            return float("nan")
        return float(np.median(np.diff(self.time_s)))

    @property
    def format(self) -> str:
        return self.raw.format

    @property
    def sha256(self) -> str:
        return self.raw.sha256

    @property
    def brake_onset_s(self) -> float | None:
        return self.metadata.get("brake_onset_s")

    def require(self, *roles: str) -> None:
        """Raise :class:`RunFormatError` naming the channel if any of ``roles`` is missing."""
        for role in roles:
            if getattr(self, self._ROLE_FIELDS[role]) is None:
                # the displacement is integrated from the speed: the speed channel is what is missing
                channel_role = "speed" if role == "displacement" else role
                wanted = (self.channels.get(channel_role)
                          or DEFAULT_CHANNELS.get(channel_role, TYRE_FX_DEFAULT))
                close = self.raw.closest_names(wanted)
                hint = f"; closest channels in the file: {', '.join(close)}" if close else ""
                extra = ""
                if role == "hitch_fx":
                    extra = (" (TruckSim writes Fx_H only when a hitch plot or write request is"
                             " linked or 'write all outputs' is on)")
                elif role == "tyre_fx":
                    extra = (" (the tractor's tyre longitudinal forces: a channel per wheel, per"
                             " dual tyre or per axle of axles "
                             f"{', '.join(map(str, TRACTOR_AXLES))})")
                    wanted = wanted.split("+")[0]
                raise RunFormatError(
                    f"missing required channel {wanted!r} for {role}{extra}{hint}; "
                    f"name another channel with channel_map {{{role!r}: NAME}}",
                    source=self.raw.source,
                    location=f"channel {wanted!r}",
                )

    def signal(self, role: str) -> np.ndarray:
        """The canonical SI array for ``role`` (``"displacement"`` included), checked present."""
        self.require(role)
        return getattr(self, self._ROLE_FIELDS[role])

    def raw_si(self, channel: str) -> tuple[np.ndarray, str | None]:
        """A raw channel's values and its unit as in the file (no conversion)."""
        col = self.raw.column(channel)
        if col is None:
            raise RunFormatError(f"no channel {channel!r}", source=self.raw.source,
                                 location=f"channel {channel!r}")
        return self.raw.data[:, col], self.raw.units[col]

    def window(self, start_s: float | None, stop_s: float | None) -> np.ndarray:
        """Boolean mask of samples in ``[onset + start_s, onset + stop_s]`` (onset 0 if unknown)."""
        onset = self.brake_onset_s or 0.0
        t = self.time_s - onset
        mask = np.ones(self.n_samples, dtype=bool)
        if start_s is not None:
            mask &= t >= start_s - 1e-12
        if stop_s is not None:
            mask &= t <= stop_s + 1e-12
        return mask

    def replace(self, **changes: Any) -> Run:
        return dataclasses.replace(self, **changes)


def first_duplicate(names: Sequence[str]) -> tuple[int, int] | None:
    """Positions ``(i, j)``, ``i < j``, of the first name in ``names`` that occurs again, else ``None``.

    Readers use it to refuse a file whose channels cannot be told apart by name.
    """
    seen: dict[str, int] = {}
    for j, name in enumerate(names):
        if name in seen:
            return seen[name], j
        seen[name] = j
    return None


def parse_thesis_name(text: str) -> tuple[float, float] | None:
    """``(payload_kg, speed_kmh)`` from a thesis-style name ``BRmmsss`` in ``text``, else ``None``.

    >>> parse_thesis_name("BR20080.csv")
    (20000.0, 80.0)
    """
    m = _THESIS_NAME.search(text or "")
    if not m:
        return None
    return float(int(m.group(1)) * 1000), float(int(m.group(2)))


def _check_time(raw: RawRun, min_samples: int = MIN_SAMPLES) -> None:
    t = raw.time_s
    if t.ndim != 1 or t.shape[0] != raw.data.shape[0]:
        raise RunFormatError("time column and data disagree in length", source=raw.source)
    if t.shape[0] < max(min_samples, 1):
        raise RunFormatError(
            f"only {t.shape[0]} samples; a fit needs at least {min_samples}", source=raw.source
        )
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise RunFormatError("time is NaN or inf", source=raw.source, location=f"sample {bad}")
    if t.shape[0] < 2:
        return
    dt = np.diff(t)
    if np.any(dt <= 0):
        bad = int(np.flatnonzero(dt <= 0)[0]) + 1
        raise RunFormatError(
            f"time not strictly increasing ({float(t[bad - 1])!r} then {float(t[bad])!r} s)",
            source=raw.source, location=f"sample {bad}",
        )
    med = float(np.median(dt))
    dev = np.abs(dt - med) > UNIFORM_TOLERANCE * med
    if np.any(dev):
        bad = int(np.flatnonzero(dev)[0]) + 1
        raise RunFormatError(
            f"time not uniformly sampled: interval {float(dt[bad - 1]):.6g} s where {med:.6g} s was expected "
            f"(tolerance {UNIFORM_TOLERANCE:.0%})",
            source=raw.source, location=f"sample {bad}",
        )


def _channel_si(raw: RawRun, role: str, col: int) -> np.ndarray:
    quantity = ROLE_QUANTITIES[role]
    unit = raw.units[col] or VEHICLESIM_DEFAULTS[quantity]
    with np.errstate(over="ignore"):  # 1e308 kN overflows: refused below as implausible
        values = to_si(raw.data[:, col], unit, quantity, source=raw.source, channel=raw.names[col])
    check_plausible(values, role, SI_UNITS[quantity], channel=raw.names[col], source=raw.source,
                    time_s=raw.time_s, file_unit=unit, file_values=raw.data[:, col])
    finite = np.isfinite(values)
    # Station only cross-checks the integrated speed: a gap in it costs the check, not the run.
    if not np.all(finite) and role not in CHECK_ONLY_ROLES:
        bad = int(np.flatnonzero(~finite)[0])
        raise RunFormatError(
            f"NaN or inf at t = {raw.time_s[bad]:g} s in a channel the model uses",
            source=raw.source, location=f"channel {raw.names[col]!r}, sample {bad}",
        )
    return values


def _check_station(
    displacement: np.ndarray, station: np.ndarray, used: Mapping[str, str], warnings: list[str]
) -> None:
    """Warn when the speed integrates to another distance than the Station channel advances.

    A speed channel in the wrong units (m/s labelled km/h, say) passes every other check but would
    scale the fitted A21 and A23 silently; the distance travelled exposes it.
    """
    if not np.all(np.isfinite(station)):
        warnings.append(f"channel {used['station']!r} has NaN or inf; the distance cross-check "
                        "against the integrated speed was skipped")
        return
    from_station = float(station[-1] - station[0])
    from_speed = float(displacement[-1])
    if max(abs(from_station), abs(from_speed)) < 1.0:
        return  # at rest: nothing to compare
    gap = abs(from_speed - from_station) / max(abs(from_station), abs(from_speed))
    if gap > STATION_TOLERANCE:
        warnings.append(
            f"speed channel {used['speed']!r} integrates to {from_speed:.2f} m but "
            f"{used['station']!r} advances {from_station:.2f} m ({gap:.0%} apart): check the "
            "speed channel's units or the channel map"
        )


def _tyre_fx_channels(raw: RawRun, spec: str | None) -> list[int]:
    """Columns whose sum is the ``tyre_fx`` role; empty when the file lacks an axle's forces.

    ``spec`` is a caller's ``+``-joined channel list (every name must exist), or ``None`` for
    the tractor's wheels of :data:`TRACTOR_AXLES`: per wheel its own channel, else its two dual
    tyres; per axle its wheels, else its axle channel. A wheel's channel already carries its duals
    (TruckSim writes both), so the duals count only where the wheel has none.
    """
    if spec is not None:
        cols = []
        for name in (part.strip() for part in spec.split("+")):
            col = raw.column(name) if name else None
            if col is None:
                close = raw.closest_names(name) if name else []
                hint = f"; closest channels in the file: {', '.join(close)}" if close else ""
                raise RunFormatError(
                    f"channel {name!r} named for tyre_fx (in {spec!r}) is not in the file{hint}",
                    source=raw.source, location=f"channel {name!r}",
                )
            cols.append(col)
        return cols
    cols = []
    for axle in TRACTOR_AXLES:
        wheels = []
        for side in "LR":
            col = raw.column(f"Fx_{side}{axle}")
            if col is not None:
                wheels.append(col)
                continue
            duals = [raw.column(f"Fx_{side}{axle}{tyre}") for tyre in "io"]
            if None in duals:
                wheels = None
                break
            wheels += duals
        if wheels is None:
            col = raw.column(f"Fx_A{axle}")
            if col is None:
                return []
            wheels = [col]
        cols += wheels
    return cols


def _brake_onset(time_s: np.ndarray, brake: np.ndarray | None) -> float | None:
    if brake is None:
        return None
    peak = float(np.max(brake))
    if peak <= 0:
        return None
    idx = int(np.argmax(brake > BRAKE_ONSET_FRACTION * peak))
    return float(time_s[idx])


def build_run(
    raw: RawRun,
    *,
    name: str | None = None,
    payload_kg: float | None = None,
    speed_kmh: float | None = None,
    channel_map: Mapping[str, str] | None = None,
    min_samples: int = MIN_SAMPLES,
) -> Run:
    """Interpret a :class:`RawRun` as a :class:`Run` in SI units.

    Parameters
    ----------
    raw
        What a reader returned.
    name
        Run name; default the source file's stem.
    payload_kg, speed_kmh
        Load case and initial speed; default from a ``BRmmsss`` name in the file name or title,
        and for the speed, the speed channel at brake onset.
    channel_map
        Role -> channel name overrides of :data:`DEFAULT_CHANNELS`.
    min_samples
        Fewest samples accepted; :data:`MIN_SAMPLES` for anything that will be fitted, less for
        inspection only.

    Raises
    ------
    RunFormatError
        Bad time base, unknown role, a mapped channel the file lacks, an unknown unit, or NaN/inf in
        a used channel.
    """
    channel_map = dict(channel_map or {})
    unknown = sorted(set(channel_map) - set(ROLE_QUANTITIES))
    if unknown:
        raise RunFormatError(
            f"unknown channel role(s) {', '.join(map(repr, unknown))}; expected some of "
            f"{', '.join(ROLE_QUANTITIES)}",
            source=raw.source,
        )
    if raw.retime is not None:
        raw = raw.retime(channel_map.get("hitch_fx", DEFAULT_CHANNELS["hitch_fx"]))
    check_time_plausible(raw.time_s, raw.source)  # first: 1e308 s would overflow the step checks
    _check_time(raw, min_samples)
    warnings: list[str] = list(raw.notes)
    used: dict[str, str] = {}
    si: dict[str, np.ndarray] = {}
    for role, default in DEFAULT_CHANNELS.items():
        wanted = channel_map.get(role, default)
        col = raw.column(wanted)
        if col is None:
            if role in channel_map:
                close = raw.closest_names(wanted)
                hint = f"; closest channels in the file: {', '.join(close)}" if close else ""
                raise RunFormatError(
                    f"channel {wanted!r} named for {role} is not in the file{hint}",
                    source=raw.source, location=f"channel {wanted!r}",
                )
            continue
        used[role] = raw.names[col]
        si[role] = _channel_si(raw, role, col)

    tyre_cols = _tyre_fx_channels(raw, channel_map.get("tyre_fx"))
    if tyre_cols:
        # a tyre force is a force like the hitch's and shares its plausibility limit
        si["tyre_fx"] = np.sum([_channel_si(raw, "hitch_fx", col) for col in tyre_cols], axis=0)
        used["tyre_fx"] = "+".join(raw.names[col] for col in tyre_cols)

    t = raw.time_s
    speed = si.get("speed")
    accel = si.get("accel")
    accel_source = "channel" if accel is not None else None
    displacement = None
    if speed is not None:
        if accel is None:
            with np.errstate(over="ignore"):  # a step of 1e-300 s: refused just below
                accel = np.gradient(speed, t) if t.shape[0] > 1 else np.zeros_like(speed)
            accel_source = "differentiated speed"
            check_plausible(accel, "accel", SI_UNITS["acceleration"], channel=used["speed"],
                            source=raw.source, time_s=t,
                            what="acceleration differentiated from the speed")
        displacement = np.concatenate([[0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t))])

    station = si.get("station")
    if displacement is not None and station is not None:
        _check_station(displacement, station, used, warnings)

    brake = si.get("brake")
    onset = _brake_onset(t, brake)
    speed_from_channel = None
    if speed is not None:
        idx = 0 if onset is None else int(np.searchsorted(t, onset))
        speed_from_channel = float(speed[idx] * 3.6)

    stem = re.sub(r"\.(csv|erd|bin|vs|vsb|mat|mf4|mdf)$", "", raw.source, flags=re.IGNORECASE)
    from_name = parse_thesis_name(name or "") or parse_thesis_name(stem) or parse_thesis_name(raw.title)
    payload_source = speed_source = None
    if payload_kg is not None:
        payload_source = "argument"
    elif from_name:
        payload_kg, payload_source = from_name[0], "name"
    if speed_kmh is not None:
        speed_source = "argument"
    elif from_name:
        speed_kmh, speed_source = from_name[1], "name"
    elif speed_from_channel is not None:
        speed_kmh, speed_source = round(speed_from_channel, 3), "channel"
    if speed_kmh is not None and speed_from_channel is not None and abs(speed_kmh - speed_from_channel) > 2.0:
        warnings.append(
            f"initial speed {speed_kmh:g} km/h ({speed_source}) disagrees with the speed channel "
            f"{used['speed']!r} at brake onset: {speed_from_channel:.2f} km/h"
        )

    metadata = {
        "accel_source": accel_source,
        "payload_source": payload_source,
        "speed_source": speed_source,
        "speed_kmh_from_channel": speed_from_channel,
        "brake_onset_s": onset,
        "warnings": warnings,
    }
    return Run(
        name=name or stem,
        time_s=t,
        raw=raw,
        channels=used,
        speed_mps=speed,
        accel_mps2=accel,
        displacement_m=displacement,
        hitch_fx_N=si.get("hitch_fx"),
        hitch_fz_N=si.get("hitch_fz"),
        brake_MPa=brake,
        trailer_speed_mps=si.get("trailer_speed"),
        trailer_accel_mps2=si.get("trailer_accel"),
        tyre_fx_N=si.get("tyre_fx"),
        payload_kg=None if payload_kg is None else float(payload_kg),
        speed_kmh=None if speed_kmh is None else float(speed_kmh),
        metadata=metadata,
    )


def run_from_arrays(
    name: str,
    time_s: np.ndarray,
    channels: Mapping[str, np.ndarray],
    units: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> Run:
    """A :class:`Run` from in-memory arrays (tests, synthesis): ``channels`` is name -> values.

    ``units`` defaults to VehicleSim's output units for the default channel names
    (``Vx`` km/h, ``Ax`` g, forces N, ``Pbk_Con`` MPa, ``Station`` m).
    """
    names = tuple(channels)
    data = np.column_stack([np.asarray(channels[n], dtype=np.float64) for n in names])
    units = dict(units or {})
    raw = RawRun(
        source=name,
        format="memory",
        names=names,
        units=tuple(units.get(n) for n in names),
        data=data,
        time_s=np.asarray(time_s, dtype=np.float64),
    )
    return build_run(raw, name=name, **kwargs)
