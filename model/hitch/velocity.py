"""``velocity``: thesis Eq. 5, ``F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br - O_ff``.

Its coefficients, columns and plain reference are shared by the models built on Eq. 5
(``legacy``, ``two-mode``).
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from model.hitch.base import HitchModel, Parameter

__all__ = ["VelocityModel"]

VELOCITY_PARAMS = (
    Parameter("A21", "N s/m", "velocity coefficient (-A21 v)"),
    Parameter("A22", "kg", "acceleration coefficient (-A22 a), of the order of the semitrailer mass"),
    Parameter("A23", "N/m", "displacement coefficient (+A23 x)"),
    Parameter("B24", "1", "vertical hitch force coefficient (-B24 F_zh)"),
    Parameter("C25", "N/MPa", "brake signal coefficient (-C25 S_br)"),
    Parameter("O_ff", "N", "offset (-O_ff)"),
)

VELOCITY_ROLES = ("speed", "accel", "displacement", "brake")

QUASI_STATIC_FZ_HINT = (("B24",), "typical when F_zh is quasi-static, so B24 F_zh mimics the "
                                  "acceleration and offset terms")
"""The usual cause of an ill-conditioned Eq. 5 fit, for :meth:`HitchModel.conditioning_hints`."""


def velocity_columns(signals: Mapping[str, np.ndarray], fz_N: np.ndarray) -> np.ndarray:
    """Columns of thesis Eq. 5 with their signs: [-v, -a, +x, -F_zh, -S_br, -1]."""
    v = signals["speed"]
    return np.column_stack([
        -v,
        -signals["accel"],
        signals["displacement"],
        -fz_N,
        -signals["brake"],
        -np.ones_like(v),
    ])


def eq5_by_terms(p: Mapping[str, float], suffix: str, signals: Mapping[str, np.ndarray],
                 fz: np.ndarray) -> np.ndarray:
    """Thesis Eq. 5 written out term by term for one coefficient set (``suffix`` ``""``,
    ``"_brake"``, ...); a missing ``A21`` is the legacy model's zero."""
    v, a, x, s = (signals.get("speed"), signals["accel"], signals["displacement"],
                  signals["brake"])
    a21 = p.get("A21" + suffix, 0.0)
    vterm = a21 * v if v is not None else 0.0
    return (-vterm - p["A22" + suffix] * a + p["A23" + suffix] * x - p["B24" + suffix] * fz
            - p["C25" + suffix] * s - p["O_ff" + suffix])


class VelocityModel(HitchModel):
    """Thesis Eq. 5: F_xh = -A21 v - A22 a + A23 x - B24 F_zh - C25 S_br - O_ff."""

    name = "velocity"
    description = "thesis Eq. 5, the new braking hitch model with a velocity term"

    def _linear_parameters(self) -> tuple[Parameter, ...]:
        return VELOCITY_PARAMS

    def _column_roles(self) -> tuple[str, ...]:
        return VELOCITY_ROLES

    def _columns(self, signals, fz_N):
        return velocity_columns(signals, fz_N)

    def conditioning_hints(self):
        return (QUASI_STATIC_FZ_HINT,)

    def naive_static(self, p, signals, fz_N):
        return eq5_by_terms(p, "", signals, fz_N)
