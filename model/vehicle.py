"""Vehicle parameters of the tractor-semitrailer, defaults from the thesis's Table 1.

Table 1 is attributed there to Salaani et al. (2003); several values equal TruckSim's default
tractor. Symbols follow the thesis: unit 1 the tractor, unit 2 the semitrailer.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

from model.units import G0


@dataclass(frozen=True)
class VehicleParams:
    """Geometry and inertia of the combination (SI units).

    Attributes
    ----------
    m1_kg, m2_kg
        Tractor and semitrailer mass. Table 1's ``m2`` (28 730 kg) is a laden semitrailer; for a
        load case use :meth:`with_semitrailer_mass` with tare + payload.
    H_m, H1_m, H2_m
        Tractor CG height, hitch (fifth-wheel) height, semitrailer CG height.
    B1_m, C1_m
        Tractor CG to rear (drive) axle, CG to front (steer) axle.
    D1_m
        Hitch ahead of the tractor rear axle (an assumption, not printed in the thesis; docs/domain.md).
    B2_m, C2_m
        Semitrailer CG to its axle, hitch to semitrailer CG: static F_zh = m2 g B2/(B2+C2).
    wheel_radius_m, wheel_inertia_kgm2
        Rolling radius and spin inertia of one wheel.
    A1_m2, A2_m2
        Frontal areas of tractor and semitrailer for drag.
    I1_kgm2, I2_kgm2
        Pitch inertias.
    Cd, Cr
        Drag coefficient and rolling-resistance coefficient.
    K1, K2
        The thesis's "uncertainty compensators" of the load-transfer equations.
    """

    m1_kg: float = 4404.0
    m2_kg: float = 28730.0
    H_m: float = 1.175
    H1_m: float = 1.100
    H2_m: float = 1.935
    B1_m: float = 1.110
    C1_m: float = 2.390
    D1_m: float = 0.750
    B2_m: float = 5.221
    C2_m: float = 4.779
    wheel_radius_m: float = 0.508
    wheel_inertia_kgm2: float = 45.3
    A1_m2: float = 2.4
    A2_m2: float = 4.2
    I1_kgm2: float = 35402.0
    I2_kgm2: float = 171363.0
    Cd: float = 0.29
    Cr: float = 0.005
    K1: float = 0.95
    K2: float = 0.95

    @property
    def trailer_wheelbase_m(self) -> float:
        """Hitch to semitrailer axle, B2 + C2."""
        return self.B2_m + self.C2_m

    @property
    def static_hitch_fz_N(self) -> float:
        """Static vertical hitch force on level road, m2 g B2 / (B2 + C2)."""
        return self.m2_kg * G0 * self.B2_m / self.trailer_wheelbase_m

    def with_semitrailer_mass(self, m2_kg: float) -> VehicleParams:
        return dataclasses.replace(self, m2_kg=float(m2_kg))

    def replace(self, **changes: float) -> VehicleParams:
        return dataclasses.replace(self, **changes)


TABLE1 = VehicleParams()
"""The thesis's Table 1 as given."""

DEFAULT_TRAILER_TARE_KG = 8730.0
"""Semitrailer tare (empty) mass. Chosen so that the thesis's 20 t load case gives exactly Table 1's
m2 = 28 730 kg; a semitrailer of this class (three-axle box or curtain-sider) weighs 7-9 t empty."""


def semitrailer_mass_kg(payload_kg: float, tare_kg: float = DEFAULT_TRAILER_TARE_KG) -> float:
    """Semitrailer mass of a load case: tare plus cargo."""
    return float(tare_kg) + float(payload_kg)
