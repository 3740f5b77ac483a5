"""Semitrailer load transfer and longitudinal balance: thesis Eq. 1-4.

Symbols follow the thesis (see :class:`model.vehicle.VehicleParams`): m2 semitrailer mass, H2 its
CG height, H1 hitch height, B2 CG to trailer axle, C2 hitch to CG, K2 the "uncertainty
compensator", a_x2 the semitrailer's longitudinal acceleration, phi the road grade (uphill
positive)::

    dW_T2 = m2 (H2 - H1) K2 / (B2 + C2) * a_x2                                       (Eq. 1)
    F_zh  = m2 g / (B2 + C2) * [B2 cos(phi) - (H2 - H1) sin(phi)] - dW_T2            (Eq. 2)
    F_z3  = m2 g / (2 (B2 + C2)) * [C2 cos(phi) + (H2 - H1) sin(phi)] + dW_T2 / 2    (Eq. 3)
    m2 a_x2 = 2 F_x3 + F_xh - F_d2 - m2 g sin(phi)                                   (Eq. 4)

Eq. 3 carries ``+ (H2 - H1) sin(phi)``, not the thesis's printed ``-``: only then does vertical
equilibrium ``F_zh + 2 F_z3 = m2 g cos(phi)`` hold on a grade (docs/domain.md, "Load transfer").

Sign of the transfer: braking is ``a_x2 < 0``, so ``dW_T2 < 0`` and F_zh *rises* above its static
value while the trailer axle unloads (the thesis: "during braking, the load is passed to the hitch
joint").

Broadcasting
------------
Every function takes numpy arrays. ``K2`` may carry a leading particle axis: a ``K2`` of shape
``(P,)`` with ``a_x2`` of shape ``(n,)`` gives ``(P, n)`` (trailing axes are added to ``K2`` for each
axis of ``a_x2``). A scalar or ``None`` ``K2`` (``None``: the vehicle's own ``K2``) keeps the shape
of ``a_x2``. ``grade_rad`` broadcasts with ``a_x2`` as numpy does.
"""

from __future__ import annotations

import numpy as np

from model.units import G0
from model.vehicle import VehicleParams

__all__ = [
    "AIR_DENSITY_KGM3",
    "hitch_fz_N",
    "load_transfer_N",
    "static_hitch_fz_N",
    "trailer_accel_mps2",
    "trailer_axle_fx_N",
    "trailer_axle_fz_N",
    "trailer_longitudinal_balance",
    "trailer_resistance_N",
    "trailer_wheel_fz_N",
]

AIR_DENSITY_KGM3 = 1.2
"""Air density for the semitrailer's drag (docs/domain.md, "The reference simulator's targets")."""


def _k2_over(K2, a: np.ndarray, vehicle: VehicleParams) -> np.ndarray:
    """``K2`` shaped to broadcast as a leading particle axis in front of ``a``'s axes."""
    k = np.asarray(vehicle.K2 if K2 is None else K2, dtype=np.float64)
    if k.ndim >= 1 and a.ndim >= 1:
        k = k.reshape(k.shape + (1,) * a.ndim)
    return k


def load_transfer_N(vehicle: VehicleParams, a_x2_mps2, K2=None) -> np.ndarray:
    """Longitudinal load transfer of the semitrailer, dW_T2 (N), thesis Eq. 1.

    Parameters
    ----------
    vehicle
        Geometry and the semitrailer mass ``m2_kg`` of the load case.
    a_x2_mps2
        Semitrailer longitudinal acceleration (m/s^2), any shape; negative in braking.
    K2
        Uncertainty compensator: ``None`` for ``vehicle.K2``, a scalar, or ``(P,)`` for a swarm.

    Returns
    -------
    numpy.ndarray
        ``m2 (H2 - H1) K2 / (B2 + C2) * a_x2``; negative in braking.
    """
    a = np.asarray(a_x2_mps2, dtype=np.float64)
    k = _k2_over(K2, a, vehicle)
    gain = vehicle.m2_kg * (vehicle.H2_m - vehicle.H1_m) / vehicle.trailer_wheelbase_m
    return gain * k * a


def static_hitch_fz_N(vehicle: VehicleParams, grade_rad=0.0) -> np.ndarray:
    """Static part of Eq. 2: ``m2 g / (B2 + C2) [B2 cos(phi) - (H2 - H1) sin(phi)]`` (N)."""
    phi = np.asarray(grade_rad, dtype=np.float64)
    dh = vehicle.H2_m - vehicle.H1_m
    return (vehicle.m2_kg * G0 / vehicle.trailer_wheelbase_m
            * (vehicle.B2_m * np.cos(phi) - dh * np.sin(phi)))


def hitch_fz_N(vehicle: VehicleParams, a_x2_mps2, grade_rad=0.0, K2=None) -> np.ndarray:
    """Vertical hitch force F_zh (N), thesis Eq. 2: static share minus the load transfer.

    Parameters
    ----------
    vehicle
        Geometry and semitrailer mass.
    a_x2_mps2
        Semitrailer acceleration (m/s^2).
    grade_rad
        Road grade phi (rad), uphill positive; scalar or broadcastable with ``a_x2_mps2``.
    K2
        See :func:`load_transfer_N`.
    """
    return static_hitch_fz_N(vehicle, grade_rad) - load_transfer_N(vehicle, a_x2_mps2, K2)


def trailer_wheel_fz_N(vehicle: VehicleParams, a_x2_mps2, grade_rad=0.0, K2=None) -> np.ndarray:
    """Vertical force on one trailer wheel F_z3 (N), thesis Eq. 3 with the ``+ sin`` correction.

    The trailer axle has two wheels: ``F_zh + 2 F_z3 = m2 g cos(phi)``.
    """
    phi = np.asarray(grade_rad, dtype=np.float64)
    dh = vehicle.H2_m - vehicle.H1_m
    static = (vehicle.m2_kg * G0 / (2.0 * vehicle.trailer_wheelbase_m)
              * (vehicle.C2_m * np.cos(phi) + dh * np.sin(phi)))
    return static + 0.5 * load_transfer_N(vehicle, a_x2_mps2, K2)


def trailer_axle_fz_N(vehicle: VehicleParams, a_x2_mps2, grade_rad=0.0, K2=None) -> np.ndarray:
    """Vertical force on the whole trailer axle, ``2 F_z3`` (N)."""
    return 2.0 * trailer_wheel_fz_N(vehicle, a_x2_mps2, grade_rad, K2)


def trailer_resistance_N(
    vehicle: VehicleParams,
    speed_mps,
    axle_fz_N=None,
    air_density_kgm3: float = AIR_DENSITY_KGM3,
) -> np.ndarray:
    """Running resistance of the semitrailer F_d2 (N), positive against forward motion.

    Aerodynamic drag ``0.5 rho Cd A2 v|v|`` plus, when ``axle_fz_N`` is given, rolling resistance
    ``Cr * axle_fz_N`` of its axle. The thesis names F_d2 without defining it; this is the usual
    reading.
    """
    v = np.asarray(speed_mps, dtype=np.float64)
    drag = 0.5 * air_density_kgm3 * vehicle.Cd * vehicle.A2_m2 * v * np.abs(v)
    if axle_fz_N is None:
        return drag
    return drag + vehicle.Cr * np.asarray(axle_fz_N, dtype=np.float64) * np.sign(v)


def trailer_axle_fx_N(
    vehicle: VehicleParams,
    a_x2_mps2,
    hitch_fx_N,
    *,
    resistance_N=0.0,
    grade_rad=0.0,
) -> np.ndarray:
    """Eq. 4 solved for the trailer axle's longitudinal tyre force ``2 F_x3`` (N).

    ``2 F_x3 = m2 a_x2 - F_xh + F_d2 + m2 g sin(phi)``; negative when the trailer brakes.
    """
    m2 = vehicle.m2_kg
    return (m2 * np.asarray(a_x2_mps2, dtype=np.float64) - np.asarray(hitch_fx_N, dtype=np.float64)
            + np.asarray(resistance_N, dtype=np.float64)
            + m2 * G0 * np.sin(np.asarray(grade_rad, dtype=np.float64)))


def _trailer_net_force_N(vehicle: VehicleParams, hitch_fx_N, axle_fx_N, resistance_N,
                         grade_rad) -> np.ndarray:
    """The right side of Eq. 4, ``2 F_x3 + F_xh - F_d2 - m2 g sin(phi)`` (N)."""
    return (np.asarray(axle_fx_N, dtype=np.float64) + np.asarray(hitch_fx_N, dtype=np.float64)
            - np.asarray(resistance_N, dtype=np.float64)
            - vehicle.m2_kg * G0 * np.sin(np.asarray(grade_rad, dtype=np.float64)))


def trailer_accel_mps2(
    vehicle: VehicleParams,
    hitch_fx_N,
    axle_fx_N,
    *,
    resistance_N=0.0,
    grade_rad=0.0,
) -> np.ndarray:
    """Eq. 4 solved for the semitrailer acceleration a_x2 (m/s^2)."""
    return _trailer_net_force_N(vehicle, hitch_fx_N, axle_fx_N, resistance_N, grade_rad) / vehicle.m2_kg


def trailer_longitudinal_balance(
    vehicle: VehicleParams,
    a_x2_mps2,
    hitch_fx_N,
    axle_fx_N,
    *,
    resistance_N=0.0,
    grade_rad=0.0,
) -> np.ndarray:
    """Residual of Eq. 4 (N): ``m2 a_x2 - (2 F_x3 + F_xh - F_d2 - m2 g sin(phi))``.

    Zero where the semitrailer's longitudinal forces balance its inertia; a check on recorded or
    simulated channels (``axle_fx_N`` is ``2 F_x3``, the sum over the trailer axle's wheels).
    """
    return (vehicle.m2_kg * np.asarray(a_x2_mps2, dtype=np.float64)
            - _trailer_net_force_N(vehicle, hitch_fx_N, axle_fx_N, resistance_N, grade_rad))
