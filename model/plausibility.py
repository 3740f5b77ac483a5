"""Physical plausibility of a run's channels: values beyond any road vehicle are refused at read.

A finite but absurd value (a hitch force of ``1e308`` N) passes every format check, yet squares to
infinity in the fit's cost and makes bounds and reports non-finite. Each role's channel is checked
in SI units against a limit well beyond what any vehicle reaches; the limits and their reasons are
in ``docs/limits.md``.
"""

from __future__ import annotations

import numpy as np

from model.errors import RunFormatError

__all__ = ["LIMITS", "TIME_LIMIT_S", "check_plausible", "check_time_plausible"]

LIMITS: dict[str, float] = {
    "speed": 150.0,  # m/s (540 km/h): above the fastest road car ever timed (~136 m/s)
    "trailer_speed": 150.0,
    "accel": 100.0,  # m/s^2 (about 10 g): ten times a full brake application of any road vehicle
    "trailer_accel": 100.0,
    "hitch_fx": 1e8,  # N (100 MN): some 250 times the force a 40 t combination can put on its hitch
    "hitch_fz": 1e8,
    "brake": 1000.0,  # MPa (10 000 bar): above any hydraulic circuit; air brakes work near 1 MPa
    "station": 1e7,  # m (10 000 km): no run covers a quarter of the earth's circumference
}
"""Largest magnitude accepted per role, in the SI unit of its quantity (see ``docs/limits.md``)."""

TIME_LIMIT_S = 1e7
"""Largest magnitude of a sample time (s, about 116 days): a braking run lasts seconds."""


def _first_beyond(values: np.ndarray, limit: float, finite_in_file: np.ndarray | None = None) -> int | None:
    beyond = np.abs(values) > limit
    if finite_in_file is not None:
        # NaN and inf in the file are the finite-value check's to refuse (or tolerate); an inf
        # here that was finite in the file overflowed in the unit conversion: implausible
        beyond &= finite_in_file
    return int(np.argmax(beyond)) if beyond.any() else None


def check_plausible(values_si: np.ndarray, role: str, unit: str, *, channel: str, source: str,
                    time_s: np.ndarray, file_unit: str | None = None,
                    file_values: np.ndarray | None = None, what: str | None = None) -> None:
    """Raise :class:`RunFormatError` if a finite value of ``role``'s channel exceeds its limit.

    Parameters
    ----------
    values_si
        The channel in SI units.
    role
        A key of :data:`LIMITS`.
    unit
        The SI unit of ``values_si`` (that of the role's quantity), for the message.
    channel, source
        Channel and file names for the message.
    time_s
        Sample times, to say when the value occurs.
    file_unit, file_values
        The unit and values as the file has them, quoted beside the SI value when they differ.
    what
        How to call the values when they are not the channel itself (e.g. a derivative of it).

    Raises
    ------
    RunFormatError
        Naming the file, the channel and sample, the value, the time and the limit.
    """
    limit = LIMITS[role]
    i = _first_beyond(values_si, limit, None if file_values is None else np.isfinite(file_values))
    if i is None:
        return
    value = float(values_si[i])
    as_read = ""
    if file_values is not None and file_unit and file_unit != unit:
        as_read = f" ({float(file_values[i]):g} {file_unit} in the file)"
    raise RunFormatError(
        f"{what or role.replace('_', ' ')} of {value:g} {unit}{as_read} at t = {float(time_s[i]):g} s "
        f"is beyond any vehicle: the limit is |{role}| <= {limit:g} {unit} (docs/limits.md); "
        "check the channel's units, the channel map, or the file",
        source=source, location=f"channel {channel!r}, sample {i}",
    )


def check_time_plausible(time_s: np.ndarray, source: str) -> None:
    """Raise :class:`RunFormatError` if a finite sample time exceeds :data:`TIME_LIMIT_S`."""
    i = _first_beyond(time_s, TIME_LIMIT_S)
    if i is not None:
        raise RunFormatError(
            f"time {float(time_s[i]):g} s is beyond any braking run: the limit is |t| <= "
            f"{TIME_LIMIT_S:g} s (docs/limits.md)", source=source, location=f"sample {i}",
        )
