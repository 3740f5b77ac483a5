"""Unit names as TruckSim and users write them, and conversion to SI.

Each quantity has one SI unit; every spelling we accept maps to a factor (and, for none of the
quantities here, an offset) onto it. An unknown unit is an error, never a guess.
"""

from __future__ import annotations

import numpy as np

from model.errors import RunFormatError

G0 = 9.80665
"""Standard acceleration of gravity (m/s^2), used for ``g`` conversions."""

SI_UNITS: dict[str, str] = {
    "time": "s",
    "speed": "m/s",
    "acceleration": "m/s2",
    "force": "N",
    "pressure": "MPa",  # the brake signal stays in MPa: that is what the thesis's C25 multiplies
    "length": "m",
    "angle": "rad",
}

# VehicleSim's default output units, used where a file carries none (CSV).
VEHICLESIM_DEFAULTS: dict[str, str] = {
    "time": "s",
    "speed": "km/h",
    "acceleration": "g",
    "force": "N",
    "pressure": "MPa",
    "length": "m",
    "angle": "deg",
}

_FACTORS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "sec": 1.0, "ms": 1e-3, "min": 60.0},
    "speed": {
        "m/s": 1.0, "mps": 1.0, "m/sec": 1.0,
        "km/h": 1 / 3.6, "kph": 1 / 3.6, "kmh": 1 / 3.6, "km/hr": 1 / 3.6,
        "mph": 0.44704, "mi/h": 0.44704, "ft/s": 0.3048,
    },
    "acceleration": {
        "m/s2": 1.0, "m/s^2": 1.0, "m/s/s": 1.0, "m/s²": 1.0, "mps2": 1.0,
        "g": G0, "g's": G0, "gs": G0, "ft/s2": 0.3048, "ft/s^2": 0.3048,
    },
    "force": {"n": 1.0, "kn": 1e3, "mn": 1e6, "lbf": 4.4482216152605, "lb": 4.4482216152605, "kgf": G0},
    "pressure": {
        "mpa": 1.0, "kpa": 1e-3, "pa": 1e-6, "bar": 0.1, "mbar": 1e-4,
        "psi": 0.006894757293168361, "atm": 0.101325,
    },
    "length": {"m": 1.0, "km": 1e3, "mm": 1e-3, "cm": 1e-2, "ft": 0.3048, "mi": 1609.344},
    "angle": {"rad": 1.0, "deg": np.pi / 180.0, "°": np.pi / 180.0},
}

# Spellings are case-insensitive (TruckSim writes "N" and "MPa", users "kN", "KN" or "KM/H"; every
# key above is lower case) except for accelerations: "g" is gravity, but "G" is not a unit.
_CASE_SENSITIVE = {"acceleration"}


def _normalise(unit: str, quantity: str) -> str:
    u = unit.strip().replace(" ", "")
    return u if quantity in _CASE_SENSITIVE else u.lower()


def known_units(quantity: str) -> list[str]:
    """The unit spellings accepted for ``quantity``."""
    return sorted(_FACTORS[quantity])


def si_factor(unit: str, quantity: str, *, source: str | None = None, channel: str | None = None) -> float:
    """Factor that converts a value in ``unit`` to the SI unit of ``quantity``.

    Raises
    ------
    RunFormatError
        If ``unit`` is not a known spelling for ``quantity``; the message lists the known ones.
    """
    if quantity not in _FACTORS:
        raise ValueError(f"unknown quantity {quantity!r}")
    table = _FACTORS[quantity]
    key = _normalise(unit, quantity)
    if key not in table:
        raise RunFormatError(
            f"unknown {quantity} unit {unit!r}; expected one of {', '.join(known_units(quantity))}",
            source=source,
            location=f"channel {channel!r}" if channel else None,
        )
    return table[key]


def to_si(
    values: np.ndarray, unit: str, quantity: str, *, source: str | None = None, channel: str | None = None
) -> np.ndarray:
    """``values`` in ``unit`` converted to the SI unit of ``quantity`` (a new float64 array)."""
    return np.asarray(values, dtype=np.float64) * si_factor(unit, quantity, source=source, channel=channel)
