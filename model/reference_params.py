"""Every parameter the reference braking simulator adds to the thesis's Table 1, in one place.

Table 1 (:class:`model.vehicle.VehicleParams`) gives masses, geometry, pitch inertias, the wheel,
drag and rolling resistance. It does not give the suspension, the tyre, the brakes or the fifth
wheel's compliance; those are here, each with its source or reasoning. The calibrated values
(brake gains, tyre friction) were tuned so that the simulator meets the realism targets of
docs/domain.md ("targets") and the thesis's Table 3 at once; see ``docs/reference-model.md`` for the
calibration and the figures it produced.

Conventions: "per wheel" is one wheel end (left or right) of an axle, "per axle" both. Pressures
are in MPa (TruckSim's ``Pbk_Con`` unit), torques in N m.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

__all__ = ["DEFAULT_PARAMS", "SECOND_VEHICLE_PARAMS", "SECOND_VEHICLE_TARE_KG", "ReferenceParams"]


@dataclass(frozen=True)
class ReferenceParams:
    """Suspension, tyre, brake, fifth-wheel and manoeuvre parameters of the reference model.

    Tuples of three are per axle: steer (tractor front), drive (tractor rear), semitrailer.

    Attributes
    ----------
    suspension_stiffness_Npm
        Vertical stiffness per axle (both sides; suspension and tyre in series, lumped, since the
        model has no unsprung masses). docs/domain.md: 0.25-0.5 MN/m per side on the steer axle,
        0.7-1.0 MN/m per side on drive and trailer axles; we take 0.4, 0.9 and 1.0 MN/m per side.
        The trailer axle gets the stiff end because one axle carries up to 18.5 t here.
    suspension_damping_Nspm
        Vertical damping per axle (both sides): docs/domain.md: 15-30 kN s/m per side; 20, 30 and 30.
    hitch_stiffness_x_Npm, hitch_stiffness_z_Npm
        Fifth-wheel compliance, longitudinal and vertical. docs/domain.md: of the order of 1e7 N/m; a
        spring-damper rather than a rigid constraint (reasoning in ``docs/reference-model.md``).
    hitch_damping_x_Nspm, hitch_damping_z_Nspm
        Fifth-wheel damping: about 30 % of critical for the tractor-against-semitrailer mode
        (reduced mass 3.6-4.0 t), so the coupling does not ring at brake application.
    tyre_B, tyre_C, tyre_E, tyre_mu
        Magic Formula longitudinal force ``F = mu Fz sin(C atan(B k - E (B k - atan(B k))))`` on
        the wheel's dynamic vertical load. Shape: the measured truck tyre of docs/domain.md (B 5.4,
        C 1.40, E -4.5: flat beyond the peak at slip 0.19, a locked wheel slides at 0.84 of the
        peak). Peak friction 0.90 (dry asphalt; the targets' 0.85 and the measured 0.84 are
        the same road within the spread of truck tyres). Calibrated: at 0.85 the 20 t
        semitrailer axle brakes exactly at the tyre's peak (slip 0.185), where the smallest
        change flips the wheel between rolling and locked; 0.90 leaves it a 6 % margin.
    tyre_relaxation_m
        Longitudinal relaxation length: carcass stiffness = slip stiffness / relaxation length.
        Truck tyres: 0.3-0.6 m; 0.4 m.
    tyre_low_speed_damping_sm
        Carcass damping at standstill, per newton of static wheel load (N s/m per N): 2.0 gives
        about three quarters of critical damping for the combination rocking on its tyres as one
        body, so the rock-back after the stop (the tyres' wind-up, 3-5 cm) dies within half a
        second.
    tyre_low_speed_mps
        The carcass damping fades in linearly below this speed (as MF-Tyre's low-speed damping).
    tyre_min_speed_mps
        Floor of the slip's reference speed: the guard that keeps the slip finite at standstill.
        The dynamic carcass deflection (after Rill's first-order tyre dynamics) then holds the
        vehicle like a spring, so it neither creeps nor needs the slip to be meaningful at rest.
    brake_delay_s
        Pneumatic transport delay from the treadle to each axle's chamber. docs/domain.md: steer 0.20,
        drive 0.25, semitrailer 0.35 s (the trailer's air travels through the glad hands and the
        relay valve).
    brake_lag_s
        First-order lag of the chamber pressure after the delay. docs/domain.md: 0.15-0.20 s; 0.15 on
        every axle (the short end: the deceleration reaches 90 % of its level 0.55-0.75 s after
        the pedal, and the FMVSS 121 stop keeps a margin).
    brake_gain_NmpMPa
        Brake torque per wheel per MPa of chamber pressure (torque = gain x pressure). Calibrated
        (``docs/reference-model.md``): at full application (``brake_pressure_MPa``) 10.5 kN m per
        steer wheel, 15.7 kN m per drive wheel, 24.0 kN m per semitrailer wheel. the targets'
        guide is about 9 / 15 / 15 kN m; the semitrailer's single axle here carries 13-18.5 t,
        the load of a tandem group, and brakes like one. With these gains the tractor's brakes
        are torque-limited at every load, the semitrailer's wheels lock when it carries 10 t and
        brake short of the tyre limit at 20 and 30 t (no load-sensing valve, no ABS).
    brake_pressure_MPa
        Full-treadle control pressure ``Pbk_Con``: 0.6895 MPa (100 psi), FMVSS 121's brake
        application pressure.
    treadle_ramp_s
        The driver's treadle application, 0 to full, linear (0.10 s: a panic stop).
    run_in_s
        Steady run-in before the treadle is applied (the speed is held by the drive axle).
    duration_s
        Length of the run: 12 s, as the thesis's TruckSim runs.
    max_step_s
        Largest integration step. The fastest mode kept is the wheel spin on its tyre carcass
        (130-180 rad/s for the semitrailer's wheels); 2.5 ms puts it at omega dt < 0.5, well inside
        the semi-implicit Euler scheme's stability limit of 2. The step is the output interval
        divided into equal parts no longer than this.
    drive_release_s
        The drive torque that holds the run-in speed is released over this time at the treadle
        application (the driver's foot leaves the throttle).
    air_density_kgpm3
        Air density for drag (docs/domain.md: 1.2).
    """

    suspension_stiffness_Npm: tuple[float, float, float] = (0.8e6, 1.8e6, 2.0e6)
    suspension_damping_Nspm: tuple[float, float, float] = (40e3, 60e3, 60e3)
    hitch_stiffness_x_Npm: float = 1.0e7
    hitch_stiffness_z_Npm: float = 1.0e7
    hitch_damping_x_Nspm: float = 1.2e5
    hitch_damping_z_Nspm: float = 1.2e5
    tyre_B: float = 5.4
    tyre_C: float = 1.40
    tyre_E: float = -4.5
    tyre_mu: float = 0.90
    tyre_relaxation_m: float = 0.4
    tyre_low_speed_damping_sm: float = 2.0
    tyre_low_speed_mps: float = 1.5
    tyre_min_speed_mps: float = 0.001
    brake_delay_s: tuple[float, float, float] = (0.20, 0.25, 0.35)
    brake_lag_s: tuple[float, float, float] = (0.15, 0.15, 0.15)
    brake_gain_NmpMPa: tuple[float, float, float] = (15.2e3, 22.8e3, 34.8e3)
    brake_pressure_MPa: float = 0.6895
    treadle_ramp_s: float = 0.10
    run_in_s: float = 1.0
    duration_s: float = 12.0
    max_step_s: float = 0.0025
    drive_release_s: float = 0.1
    air_density_kgpm3: float = 1.2

    def replace(self, **changes) -> ReferenceParams:
        return dataclasses.replace(self, **changes)

    @property
    def full_brake_torque_Nm(self) -> tuple[float, float, float]:
        """Brake torque per wheel at full treadle (gain x full pressure), per axle."""
        return tuple(g * self.brake_pressure_MPa for g in self.brake_gain_NmpMPa)


DEFAULT_PARAMS = ReferenceParams()
"""The calibrated defaults."""

SECOND_VEHICLE_TARE_KG = 6500.0
"""Semitrailer tare of the second vehicle: a lighter trailer than the default 8 730 kg."""

SECOND_VEHICLE_PARAMS = DEFAULT_PARAMS.replace(
    hitch_stiffness_x_Npm=2.0e6,
    hitch_damping_x_Nspm=5.2e4,
)
"""A second vehicle for testing that fits do not depend on one parameter set: a compliant
coupling (2 MN/m longitudinally instead of 10, a worn or rubber-mounted fifth wheel), damped at
about 30 % of critical for the tractor-against-semitrailer mode as the default one
(``2 sqrt(k m)`` with m about 3.8 t), used with :data:`SECOND_VEHICLE_TARE_KG`. The coupling's
mode drops from about 51 to 23 rad/s, into the band the brakes excite."""
