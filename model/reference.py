"""Reference tractor-semitrailer braking simulator: 12-DOF pitch plane, a batch in one integration.

No public TruckSim tractor-semitrailer braking run with hitch forces exists. This model produces
them: a two-axle tractor and a single-axle semitrailer (thesis Table 1, :mod:`model.vehicle`)
run in at a steady speed, brake with a full treadle, stop and stay at rest until the end of the
run; the results come out as :class:`~model.run.RawRun` objects with TruckSim's channel names and
units, ready for :func:`model.formats.write_run`.

Model
-----
Degrees of freedom (12): tractor x, z, pitch; semitrailer x, z, pitch; six wheel spins (left and
right of the steer, drive and semitrailer axles; identical in the pitch plane, kept separate as
the thesis counts them). First-order states besides: one tyre carcass deflection per wheel, one
chamber pressure per axle. Bodies carry their unsprung masses (no axle hop).

- Suspension: a linear spring-damper per axle between the body point above the axle and the
  ground, which cannot pull (tyre lift-off).
- Fifth wheel: a stiff linear spring-damper in x and z between the tractor's coupling point
  (D1 ahead of the drive axle, height H1) and the kingpin (C2 ahead of the semitrailer's CG).
  It is a spring-damper, not a rigid constraint: its mode (50-70 rad/s) is slower than the wheel
  modes the step has to resolve anyway, so it costs nothing, and it keeps every body's equations
  explicit and the batch free of per-step linear solves.
- Tyres: Pacejka Magic Formula longitudinal force on the wheel's dynamic load, reached through a
  first-order carcass deflection (Rill's "first order tire dynamics", as in TMeasy): the
  deflection ``e`` obeys ``c e + d e' = F_MF(slip)`` with ``slip = (omega r - u) / max(|u|, v_min)``,
  linearised with the Magic Formula's secant so that a sliding tyre's deflection stays bounded.
  At speed this is a relaxation-length model; at standstill a spring-damper that holds the
  vehicle on a grade without creeping, so the stop needs no special case.
- Brakes: treadle -> per-axle transport delay -> first-order lag -> chamber pressure; brake torque
  = gain x pressure, a Coulomb friction torque on the wheel (with the rolling-resistance torque
  ``Cr Fz r``) solved implicitly, so a wheel stops and stays stopped without chatter.
- Drag ``0.5 rho Cd A v|v|`` on each unit at its CG; road grade (uphill positive).

Integration: fixed step (at most 2.5 ms, an integer fraction of the output interval),
semi-implicit Euler for the bodies and wheels, the carcass deflections and chamber pressures
integrated exactly over a step (exponential), the wheels' low-speed carcass damping implicitly.
All arrays have a leading batch axis; one integration serves every configuration.

Calibration
-----------
Every added parameter (``model/reference_params.py``) starts from the literature values of
docs/domain.md ("targets"). Tuned, against the TruckSim column of the thesis's Table 3 (RMS of ``Fx_H``
over the 9 s after brake onset) under the realism targets: the brake torques at full treadle
(per wheel: steer 10.5, drive 15.7, semitrailer 24.0 kN m, from the targets' 9 / 15 / 15), the
tyre's peak friction (0.90, from 0.85), the chamber lags (0.15 s on every axle, the short end
of the targets' 0.15-0.20) and the treadle application (0.10 s). Result: all nine RMS values
within 19 % of Table 3 (-16 % to +19 %), laden peak deceleration 0.46-0.60 g, FMVSS 121 met at
Table 1's laden mass (74.6 m from 96.6 km/h). ``python -m model.reference --fmvss`` prints the
measured figures; ``docs/reference-model.md`` records the calibration and its limits.

Conventions
-----------
Road frame: x forward along the road, z up. Pitch positive nose down (ISO, VehicleSim). ``Fx_H``
and ``Fz_H`` are the force from the tractor on the semitrailer in the road frame: ``Fx_H`` is
negative in braking (the semitrailer pushes), ``Fz_H`` positive (the tractor carries the
kingpin). ``Ax`` is the kinematic acceleration of each unit's CG along the road, without
gravity. ``Station``/``Xo`` locate the tractor's origin (front axle), ``Xo_2`` the semitrailer's
(kingpin), 0 and -(B1 + C1 - D1) at t = 0.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model.reference_params import DEFAULT_PARAMS, ReferenceParams
from model.run import BRAKE_ONSET_FRACTION, RawRun
from model.units import G0
from model.vehicle import DEFAULT_TRAILER_TARE_KG, TABLE1, VehicleParams

__all__ = [
    "CHANNELS",
    "DEFAULT_PAYLOADS_KG",
    "DEFAULT_SPEEDS_KMH",
    "FORMAT_ALIASES",
    "BrakingCase",
    "TABLE3_TRUCKSIM_RMS_N",
    "RealismFigures",
    "generate_dataset",
    "realism_figures",
    "realism_table",
    "run_name",
    "simulate_braking",
]

DEFAULT_PAYLOADS_KG = (10000.0, 20000.0, 30000.0)
DEFAULT_SPEEDS_KMH = (60.0, 80.0, 100.0)

FORMAT_ALIASES = {"csv": "csv-native", "erd": "erd", "vs": "vs32"}
"""CLI format names -> :func:`model.formats.write_run` formats."""

_SUFFIX = {"csv-native": ".csv", "csv-converted": ".csv", "erd": ".erd", "vs32": ".vs",
           "vs64": ".vs", "mat": ".mat"}
_SIBLING = {"erd": ".bin", "vs32": ".vsb", "vs64": ".vsb"}

CHANNELS: tuple[tuple[str, str, str], ...] = (
    ("Vx", "km/h", "Longitudinal speed, tractor CG"),
    ("Ax", "g", "Longitudinal acceleration, tractor CG"),
    ("Vx_2", "km/h", "Longitudinal speed, semitrailer CG"),
    ("Ax_2", "g", "Longitudinal acceleration, semitrailer CG"),
    ("Station", "m", "Station (path) at tractor origin"),
    ("Xo", "m", "X coordinate, tractor origin"),
    ("Xo_2", "m", "X coordinate, semitrailer origin"),
    ("Fx_H", "N", "X force from hitch 1 on unit 2"),
    ("Fz_H", "N", "Z force from hitch 1 on unit 2"),
    ("Pbk_Con", "MPa", "Brake control input (treadle)"),
    ("Fz_A1", "N", "Vertical tire force, axle 1"),
    ("Fz_A2", "N", "Vertical tire force, axle 2"),
    ("Fz_A3", "N", "Vertical tire force, axle 3"),
    ("Fx_A1", "N", "Longitudinal tire force, axle 1"),
    ("Fx_A2", "N", "Longitudinal tire force, axle 2"),
    ("Fx_A3", "N", "Longitudinal tire force, axle 3"),
    ("Pitch", "deg", "Pitch, tractor"),
    ("Pitch_2", "deg", "Pitch, semitrailer"),
    ("PbkCh_L1", "MPa", "Brake actuator pressure L1"),
    ("PbkCh_L2", "MPa", "Brake actuator pressure L2"),
    ("PbkCh_L3", "MPa", "Brake actuator pressure L3"),
    ("My_Bk_L1", "N-m", "Brake moment L1"),
    ("My_Bk_L2", "N-m", "Brake moment L2"),
    ("My_Bk_L3", "N-m", "Brake moment L3"),
    ("AVy_L1", "rpm", "Wheel L1 spin"),
    ("AVy_R1", "rpm", "Wheel R1 spin"),
    ("AVy_L2", "rpm", "Wheel L2 spin"),
    ("AVy_R2", "rpm", "Wheel R2 spin"),
    ("AVy_L3", "rpm", "Wheel L3 spin"),
    ("AVy_R3", "rpm", "Wheel R3 spin"),
    ("Fx_L1", "N", "Longitudinal force, wheel L1"),
    ("Fx_R1", "N", "Longitudinal force, wheel R1"),
    ("Fx_L2", "N", "Longitudinal force, wheel L2"),
    ("Fx_R2", "N", "Longitudinal force, wheel R2"),
    ("Fx_L3", "N", "Longitudinal force, wheel L3"),
    ("Fx_R3", "N", "Longitudinal force, wheel R3"),
)
"""Output channels: TruckSim short name, unit as TruckSim writes it, long name.

The per-wheel tyre forces come last (TruckSim numbers axles through the combination: L1/R1 and
L2/R2 are the tractor's, L3/R3 the semitrailer's): channels added later go at the end so that the
noise drawn for the earlier ones stays what it was (:func:`_add_noise`)."""

_N_FIRST_CHANNELS = 30
"""Channels written before the per-wheel tyre forces were added; their noise is drawn first."""

# Channels that carry no sensor noise: positions are integrals (a noisy one would not be a
# position), Pbk_Con is the commanded treadle signal, not a measurement.
_NOISELESS = {"Station", "Xo", "Xo_2", "Pbk_Con"}

_AXLE_BODY = np.array([0, 0, 1])  # steer, drive -> tractor; trailer axle -> semitrailer
_WHEEL_AXLE = np.array([0, 0, 1, 1, 2, 2])
_RPM = 60.0 / (2.0 * math.pi)


@dataclass(frozen=True)
class BrakingCase:
    """One configuration: cargo on the semitrailer and the speed braked from."""

    payload_kg: float
    speed_kmh: float

    @property
    def name(self) -> str:
        return run_name(self.payload_kg, self.speed_kmh)


def run_name(payload_kg: float, speed_kmh: float) -> str:
    """The thesis's name ``BRmmsss``: cargo in whole tonnes (2 digits), speed in km/h (3 digits).

    Raises
    ------
    ValueError
        If the cargo is not a whole number of tonnes in 0-99 t or the speed not a whole number of
        km/h in 1-999: the name could not say what the run is.
    """
    tonnes = payload_kg / 1000.0
    if not (0 <= tonnes <= 99 and abs(tonnes - round(tonnes)) < 1e-9):
        raise ValueError(f"payload {payload_kg:g} kg cannot be named BRmmsss: whole tonnes 0-99 t expected")
    if not (1 <= speed_kmh <= 999 and abs(speed_kmh - round(speed_kmh)) < 1e-9):
        raise ValueError(f"speed {speed_kmh:g} km/h cannot be named BRmmsss: whole km/h 1-999 expected")
    return f"BR{round(tonnes):02d}{round(speed_kmh):03d}"


def _cases(configs: Iterable[Any]) -> list[BrakingCase]:
    out = []
    for c in configs:
        if isinstance(c, BrakingCase):
            out.append(c)
        elif hasattr(c, "payload_kg") and hasattr(c, "speed_kmh"):
            out.append(BrakingCase(float(c.payload_kg), float(c.speed_kmh)))
        else:
            payload, speed = c
            out.append(BrakingCase(float(payload), float(speed)))
    for c in out:
        if not (math.isfinite(c.payload_kg) and c.payload_kg >= 0):
            raise ValueError(f"payload must be a finite mass >= 0 kg, got {c.payload_kg!r}")
        if not (math.isfinite(c.speed_kmh) and c.speed_kmh > 0):
            raise ValueError(f"speed must be a finite speed > 0 km/h, got {c.speed_kmh!r}")
    if not out:
        raise ValueError("no configurations to simulate")
    return out


def tractor_axle_forces(v, sx, sz, fxh, fzh, cr):
    """The tractor's axle loads and longitudinal tyre forces in steady motion: ``fz1, fz2, fx1,
    fx2`` from the sums ``sx``, ``sz`` the axles carry (coupling, drag, grade), the coupling's
    ``fxh``, ``fzh`` and its pitch moment about the tractor's CG; the front axle rolls free
    (``fx1 = -Cr fz1``), the drive axle takes the rest."""
    r_mom = v.H_m * sx + (v.H1_m - v.H_m) * fxh + (v.B1_m - v.D1_m) * fzh
    wheelbase = v.B1_m + v.C1_m
    fz1 = (v.B1_m * sz - r_mom) / wheelbase
    fz2 = sz - fz1
    fx1 = -cr * fz1
    fx2 = sx - fx1
    return fz1, fz2, fx1, fx2


def tyre_forces(slip_v, uw, fzw, e, mu, B, C, E, v_min, d_ty0, v_low, c_ty):
    """Each wheel's longitudinal force from its slip velocity ``slip_v = omega r - u`` through the
    tyre's relaxation (the contact patch's deflection ``e``), one step of the simulator's tyre.

    The magic formula's secant slope at the present slip is the patch's stiffness per m/s of
    slip velocity; a damping ``d_ty`` fading out below ``v_low`` keeps the patch still at rest.

    Returns
    -------
    ftyre, edot
        The force (within the friction limit ``mu F_z``: the patch slides rather than carry
        more) and the deflection's rate.
    d_ty, k_v, denom
        The damping, the secant stiffness and their sum, for the wheel's Jacobian.
    """
    auw = np.abs(uw)
    vref = np.maximum(auw, v_min)
    kappa = slip_v / vref
    D = mu * fzw
    f_mf = _magic_formula(kappa, D, B, C, E)
    small = np.abs(kappa) < 1e-8
    secant = np.where(small, B * C * D, f_mf / np.where(small, 1.0, kappa))
    k_v = secant / vref                                  # N per m/s of slip velocity
    d_ty = d_ty0 * np.maximum(1.0 - auw * (1.0 / v_low), 0.0)
    denom = np.maximum(k_v + d_ty, 1e-9)
    edot = (k_v * slip_v - c_ty * e) / denom
    ftyre = np.minimum(np.maximum(c_ty * e + d_ty * edot, -D), D)
    return ftyre, edot, d_ty, k_v, denom


def tyre_deflection(e, slip_new, k_v, denom, c_ty, dt, friction_N):
    """The contact patch's deflection after a step ``dt``: exact for the tyre's coefficients
    (from :func:`tyre_forces`) frozen over the step, at the step's new slip velocity, and held
    within what the friction limit ``friction_N`` (``mu F_z``) can carry."""
    lam = c_ty / denom
    z = lam * dt
    phi1 = np.where(z > 1e-9, -np.expm1(-z) / np.maximum(z, 1e-300), 1.0)
    e = e + dt * phi1 * (k_v * slip_new / denom - lam * e)
    e_max = friction_N / c_ty
    return np.minimum(np.maximum(e, -e_max), e_max)


def _magic_formula(kappa, D, B, C, E):
    bk = B * kappa
    return D * np.sin(C * np.arctan(bk - E * (bk - np.arctan(bk))))


def _magic_formula_slope(kappa, D, B, C, E):
    bk = B * kappa
    phi = bk - E * (bk - np.arctan(bk))
    dphi = B - E * (B - B / (1.0 + bk * bk))
    return D * np.cos(C * np.arctan(phi)) * C / (1.0 + phi * phi) * dphi


def _inverse_magic_formula(force, D, B, C, E):
    """Slip at which the Magic Formula gives ``force`` (small forces: below the peak)."""
    kappa = force / (B * C * D)
    for _ in range(6):
        kappa = kappa - (_magic_formula(kappa, D, B, C, E) - force) / _magic_formula_slope(kappa, D, B, C, E)
    return kappa


@dataclass
class _Batch:
    """Constants of one integration, each with the batch as leading axis where it varies."""

    n: int
    m: np.ndarray        # (n, 2) body masses
    inertia: np.ndarray  # (n, 2) pitch inertias
    speed0: np.ndarray   # (n,) initial speed m/s
    fz0: np.ndarray      # (n, 3) static axle loads
    fh0: np.ndarray      # (n, 2) static hitch force on trailer (x, z)
    fx0_wheel: np.ndarray  # (n, 6) steady tyre forces
    drive_torque: np.ndarray  # (n,) per drive wheel, run-in
    c_tyre: np.ndarray   # (n, 6) carcass stiffness
    d_tyre: np.ndarray   # (n, 6) carcass damping at standstill
    grade_rad: float


def _static_state(cases: Sequence[BrakingCase], vehicle: VehicleParams, params: ReferenceParams,
                  tare_kg: float, grade_rad: float) -> _Batch:
    v = vehicle
    n = len(cases)
    g = G0
    cg, sg = math.cos(grade_rad), math.sin(grade_rad)
    m2 = np.array([tare_kg + c.payload_kg for c in cases])
    m1 = np.full(n, v.m1_kg)
    # Table 1's I2 belongs to its m2; other loads keep its radius of gyration.
    i2 = v.I2_kgm2 * m2 / v.m2_kg
    u0 = np.array([c.speed_kmh / 3.6 for c in cases])
    rho = params.air_density_kgpm3
    drag1 = 0.5 * rho * v.Cd * v.A1_m2 * u0 * u0
    drag2 = 0.5 * rho * v.Cd * v.A2_m2 * u0 * u0
    cr = v.Cr
    # Semitrailer: x, z and pitch balance with free-rolling wheels (Fx3 = -Cr Fz3).
    k0 = drag2 + m2 * g * sg + cr * m2 * g * cg
    fzh = (((v.H2_m * cr + v.B2_m) * m2 * g * cg + (v.H1_m - v.H2_m) * k0)
           / (v.B2_m + v.C2_m + v.H1_m * cr))
    fxh = k0 - cr * fzh
    fz3 = m2 * g * cg - fzh
    # Tractor: x and z sums, pitch about its CG.
    sx = fxh + drag1 + m1 * g * sg
    sz = fzh + m1 * g * cg
    fz1, fz2, fx1, fx2 = tractor_axle_forces(v, sx, sz, fxh, fzh, cr)
    fx3 = -cr * fz3
    r = v.wheel_radius_m
    drive_torque = r * (0.5 * fx2 + cr * 0.5 * fz2)
    fz0 = np.column_stack([fz1, fz2, fz3])
    if np.any(fz0 <= 0):
        raise ValueError("an axle carries no load in the static state: check the parameters")
    fx0_wheel = 0.5 * np.column_stack([fx1, fx1, fx2, fx2, fx3, fx3])
    fzw0 = 0.5 * fz0[:, _WHEEL_AXLE]
    slip_stiffness = params.tyre_B * params.tyre_C * params.tyre_mu * fzw0
    return _Batch(
        n=n,
        m=np.column_stack([m1, m2]),
        inertia=np.column_stack([np.full(n, v.I1_kgm2), i2]),
        speed0=u0,
        fz0=fz0,
        fh0=np.column_stack([fxh, fzh]),
        fx0_wheel=fx0_wheel,
        drive_torque=drive_torque,
        c_tyre=slip_stiffness / params.tyre_relaxation_m,
        d_tyre=params.tyre_low_speed_damping_sm * fzw0,
        grade_rad=grade_rad,
    )


def _treadle_MPa(t: np.ndarray, params: ReferenceParams) -> np.ndarray:
    x = (t - params.run_in_s) / params.treadle_ramp_s
    return params.brake_pressure_MPa * np.clip(x, 0.0, 1.0)


def _integrate(batch: _Batch, vehicle: VehicleParams, params: ReferenceParams, interval_s: float,
               progress: Callable[[int, int], None] | None) -> tuple[np.ndarray, np.ndarray]:
    """Run the batch; returns sample times (k,) and channel data (n, k, len(CHANNELS))."""
    v, p = vehicle, params
    n = batch.n
    substeps = max(1, math.ceil(interval_s / p.max_step_s - 1e-9))
    dt = interval_s / substeps
    n_samples = int(math.floor(p.duration_s / interval_s + 1e-9)) + 1
    n_steps = (n_samples - 1) * substeps
    r = v.wheel_radius_m
    iw = v.wheel_inertia_kgm2
    g = G0
    cgr, sgr = math.cos(batch.grade_rad), math.sin(batch.grade_rad)

    m = batch.m
    inertia = batch.inertia
    # Body-fixed offsets from each body's CG: axle (wheel centre) and hitch points.
    a_ax = np.array([v.C1_m, -v.B1_m, -v.B2_m])
    h_ax = np.array([r - v.H_m, r - v.H_m, r - v.H2_m])
    a_h1, h_h1 = -(v.B1_m - v.D1_m), v.H1_m - v.H_m   # coupling point on the tractor
    a_h2, h_h2 = v.C2_m, v.H1_m - v.H2_m              # kingpin on the semitrailer
    k_s = np.array(p.suspension_stiffness_Npm)
    c_s = np.array(p.suspension_damping_Nspm)
    kx, kz = p.hitch_stiffness_x_Npm, p.hitch_stiffness_z_Npm
    cx, cz = p.hitch_damping_x_Nspm, p.hitch_damping_z_Nspm
    B, C, E, mu = p.tyre_B, p.tyre_C, p.tyre_E, p.tyre_mu
    v_min = p.tyre_min_speed_mps
    v_low = p.tyre_low_speed_mps
    c_ty = batch.c_tyre
    d_ty0 = batch.d_tyre
    gains = np.array(p.brake_gain_NmpMPa)
    delays = np.array(p.brake_delay_s)
    lag_keep = np.exp(-dt / np.array(p.brake_lag_s))
    drag_coef = 0.5 * p.air_density_kgpm3 * v.Cd * np.array([v.A1_m2, v.A2_m2])
    grav_x = -m * g * sgr
    grav_z = -m * g * cgr
    fz0 = batch.fz0
    fh0x, fh0z = batch.fh0[:, 0], batch.fh0[:, 1]
    wheel_cap_rr = r * v.Cr * 0.5  # rolling-resistance torque per newton of axle load, per wheel

    # State.
    X = np.column_stack([np.full(n, -v.C1_m), np.full(n, -v.C1_m + a_h1 - a_h2)])
    Z = np.column_stack([np.full(n, v.H_m), np.full(n, v.H2_m)])
    TH = np.zeros((n, 2))
    U = np.repeat(batch.speed0[:, None], 2, axis=1)
    W = np.zeros((n, 2))
    Q = np.zeros((n, 2))
    X0, Z0 = X.copy(), Z.copy()
    fzw0 = 0.5 * fz0[:, _WHEEL_AXLE]
    kappa0 = _inverse_magic_formula(batch.fx0_wheel, mu * fzw0, B, C, E)
    u0w = batch.speed0[:, None]
    omega = (u0w + kappa0 * np.maximum(np.abs(u0w), v_min)) / r
    e = batch.fx0_wheel / c_ty
    pch = np.zeros((n, 3))
    # Hitch relative position at the static state (the preload sits at this deflection).
    hx0 = (X0[:, 0] + a_h1) - (X0[:, 1] + a_h2)
    hz0 = (Z0[:, 0] + h_h1) - (Z0[:, 1] + h_h2)

    out = np.empty((n, n_samples, len(CHANNELS)))
    times = np.arange(n_samples) * interval_s
    # Inputs known in advance: treadle, its delayed copy at each chamber (sampled at mid-step),
    # the drive torque's release.
    t_steps = np.arange(n_steps + 1) * dt
    treadle = _treadle_MPa(t_steps, p)
    chamber_cmd = _treadle_MPa((t_steps + 0.5 * dt)[:, None] - delays[None, :], p)
    release = np.clip(1.0 - (t_steps - p.run_in_s) / p.drive_release_s, 0.0, 1.0)
    drive_torque = batch.drive_torque[:, None]
    ax, az, aq = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))

    for step in range(n_steps + 1):
        # ---- kinematics
        cth, sth = np.cos(TH), np.sin(TH)
        cb, sb = cth[:, _AXLE_BODY], sth[:, _AXLE_BODY]
        Zb, Wb, Qb, Ub = Z[:, _AXLE_BODY], W[:, _AXLE_BODY], Q[:, _AXLE_BODY], U[:, _AXLE_BODY]
        rx = a_ax * cb + h_ax * sb             # axle x offset from CG (road frame)
        dz = (Zb - Z0[:, _AXLE_BODY]) - a_ax * sb + h_ax * (cb - 1.0)
        dzdot = Wb - rx * Qb
        fz = np.maximum(fz0 - k_s * dz - c_s * dzdot, 0.0)
        u_ax = Ub + (h_ax * cb - a_ax * sb) * Qb
        # hitch points
        c1, s1, c2, s2 = cth[:, 0], sth[:, 0], cth[:, 1], sth[:, 1]
        p1x = X[:, 0] + a_h1 * c1 + h_h1 * s1
        p1z = Z[:, 0] - a_h1 * s1 + h_h1 * c1
        p2x = X[:, 1] + a_h2 * c2 + h_h2 * s2
        p2z = Z[:, 1] - a_h2 * s2 + h_h2 * c2
        r1x, r1z = a_h1 * c1 + h_h1 * s1, -a_h1 * s1 + h_h1 * c1
        r2x, r2z = a_h2 * c2 + h_h2 * s2, -a_h2 * s2 + h_h2 * c2
        v1x = U[:, 0] + r1z * Q[:, 0]
        v1z = W[:, 0] - r1x * Q[:, 0]
        v2x = U[:, 1] + r2z * Q[:, 1]
        v2z = W[:, 1] - r2x * Q[:, 1]
        fhx = fh0x + kx * ((p1x - p2x) - hx0) + cx * (v1x - v2x)
        fhz = fh0z + kz * ((p1z - p2z) - hz0) + cz * (v1z - v2z)
        # ---- tyres
        fzw = 0.5 * fz[:, _WHEEL_AXLE]
        uw = u_ax[:, _WHEEL_AXLE]
        ftyre, edot, d_ty, k_v, denom = tyre_forces(omega * r - uw, uw, fzw, e, mu, B, C, E,
                                                     v_min, d_ty0, v_low, c_ty)
        # ---- brakes, drive
        tb = gains * pch                                     # per wheel, per axle (n, 3)
        tbw = tb[:, _WHEEL_AXLE]
        cap = tbw + wheel_cap_rr * fz[:, _WHEEL_AXLE]
        fx_ax = ftyre[:, 0::2] + ftyre[:, 1::2]
        # ---- body forces
        drag = drag_coef * U * np.abs(U)
        fx_t = fx_ax[:, 0] + fx_ax[:, 1] - fhx - drag[:, 0] + grav_x[:, 0]
        fx_s = fx_ax[:, 2] + fhx - drag[:, 1] + grav_x[:, 1]
        fz_t = fz[:, 0] + fz[:, 1] - fhz + grav_z[:, 0]
        fz_s = fz[:, 2] + fhz + grav_z[:, 1]
        # moments about CG, nose down positive: r_z Fx - r_x Fz; ground contact at z = 0
        mom = -Zb * fx_ax - rx * fz
        my_t = mom[:, 0] + mom[:, 1] - (r1z * fhx - r1x * fhz)
        my_s = mom[:, 2] + (r2z * fhx - r2x * fhz)
        ax[:, 0], ax[:, 1] = fx_t, fx_s
        az[:, 0], az[:, 1] = fz_t, fz_s
        aq[:, 0], aq[:, 1] = my_t, my_s
        ax /= m
        az /= m
        aq /= inertia

        if step % substeps == 0:
            k = step // substeps
            o = out[:, k, :]
            o[:, 0] = U[:, 0] * 3.6
            o[:, 1] = ax[:, 0] / g
            o[:, 2] = U[:, 1] * 3.6
            o[:, 3] = ax[:, 1] / g
            o[:, 4] = X[:, 0] + rx[:, 0]
            o[:, 5] = o[:, 4]
            o[:, 6] = p2x
            o[:, 7] = fhx
            o[:, 8] = fhz
            o[:, 9] = treadle[step]
            o[:, 10:13] = fz
            o[:, 13:16] = fx_ax
            o[:, 16:18] = np.degrees(TH)
            o[:, 18:21] = pch
            o[:, 21:24] = tb
            o[:, 24:30] = omega * _RPM
            o[:, 30:36] = ftyre
            if progress is not None:
                progress(k + 1, n_samples)
        if step == n_steps:
            break

        # ---- wheels: implicit in the carcass damping, Coulomb brake solved exactly
        jac = r * d_ty * k_v / denom
        m_eff = iw / dt + r * jac
        torque = -r * ftyre
        torque[:, 2:4] += drive_torque * release[step]
        w_free = omega + torque / m_eff
        thr = cap / m_eff
        omega = np.where(np.abs(w_free) <= thr, 0.0, w_free - np.sign(w_free) * thr)
        # ---- bodies: semi-implicit Euler
        U = U + dt * ax
        W = W + dt * az
        Q = Q + dt * aq
        X = X + dt * U
        Z = Z + dt * W
        TH = TH + dt * Q
        # ---- carcass deflection, exact for coefficients frozen over the step
        u_new = (U[:, _AXLE_BODY] + (h_ax * cb - a_ax * sb) * Q[:, _AXLE_BODY])[:, _WHEEL_AXLE]
        slip_new = omega * r - u_new
        e = tyre_deflection(e, slip_new, k_v, denom, c_ty, dt, mu * fzw)
        # ---- chamber pressures: delayed treadle through a first-order lag
        pch = chamber_cmd[step] + (pch - chamber_cmd[step]) * lag_keep
    return times, out


def simulate_braking(
    configs: Iterable[Any],
    *,
    vehicle: VehicleParams = TABLE1,
    params: ReferenceParams = DEFAULT_PARAMS,
    tare_kg: float = DEFAULT_TRAILER_TARE_KG,
    interval_s: float = 0.025,
    grade_deg: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
) -> list[RawRun]:
    """Simulate full-treadle stops of several configurations in one vectorised integration.

    Parameters
    ----------
    configs
        :class:`BrakingCase` objects, ``(payload_kg, speed_kmh)`` pairs, or objects with those
        attributes. The semitrailer's mass is ``tare_kg + payload_kg``.
    vehicle
        Geometry and inertia (thesis Table 1 by default); its ``m2_kg`` is replaced per case.
    params
        Suspension, tyre, brake, fifth-wheel and manoeuvre parameters.
    tare_kg
        Semitrailer tare.
    interval_s
        Output interval (TruckSim's default 0.025 s).
    grade_deg
        Road grade, uphill positive.
    noise
        Sensor noise: zero-mean Gaussian noise with standard deviation ``noise`` times each
        channel's own standard deviation over the run is added to every channel but the
        positions and ``Pbk_Con``. 0 (default) for none.
    seed
        Seed of the noise; each run draws from its own stream keyed by ``seed`` and its name, so a
        run's noise does not depend on which other runs share the batch.
    progress
        Called as ``progress(samples_done, samples_total)`` while integrating.

    Returns
    -------
    list of RawRun
        One per configuration, in order; ``source`` is ``BRmmsss.csv``, ``title`` starts with the
        name. Channels and units: :data:`CHANNELS`.
    """
    cases = _cases(configs)
    if not (math.isfinite(interval_s) and 0 < interval_s <= 1.0):
        raise ValueError(f"output interval must be in (0, 1] s, got {interval_s!r}")
    if not (math.isfinite(grade_deg) and abs(grade_deg) < 30):
        raise ValueError(f"grade must be within +-30 deg, got {grade_deg!r}")
    if not (math.isfinite(noise) and noise >= 0):
        raise ValueError(f"noise must be >= 0, got {noise!r}")
    if params.duration_s <= params.run_in_s:
        raise ValueError("the run must last longer than its run-in")
    batch = _static_state(cases, vehicle, params, tare_kg, math.radians(grade_deg))
    times, data = _integrate(batch, vehicle, params, interval_s, progress)
    names = tuple(c[0] for c in CHANNELS)
    units = tuple(c[1] for c in CHANNELS)
    long_names = tuple(c[2] for c in CHANNELS)
    runs = []
    for i, case in enumerate(cases):
        name = _label(case)
        values = data[i]
        if noise > 0:
            values = _add_noise(values, names, noise, seed, case)
        title = (f"{name} hitchfit reference: {case.payload_kg:g} kg cargo, {case.speed_kmh:g} km/h, "
                 f"full-treadle stop, grade {grade_deg:g} deg")
        runs.append(RawRun(
            source=f"{name}.csv",
            format="memory",
            names=names,
            units=units,
            data=np.ascontiguousarray(values),
            time_s=times.copy(),
            title=title,
            long_names=long_names,
        ))
    return runs


def _label(case: BrakingCase) -> str:
    try:
        return case.name
    except ValueError:
        return f"BR_{case.payload_kg:g}kg_{case.speed_kmh:g}kmh"


def _add_noise(values: np.ndarray, names: Sequence[str], noise: float, seed: int,
               case: BrakingCase) -> np.ndarray:
    key = [int(seed) & 0xFFFFFFFF, int(round(case.payload_kg)), int(round(case.speed_kmh * 1000))]
    rng = np.random.default_rng(key)
    # Draw the original channels' noise first, then the later ones': a run generated with the
    # same seed keeps every number it had before channels were added.
    n = values.shape[0]
    draws = np.concatenate([rng.standard_normal((n, _N_FIRST_CHANNELS)),
                            rng.standard_normal((n, values.shape[1] - _N_FIRST_CHANNELS))], axis=1)
    scale = noise * values.std(axis=0)
    for j, name in enumerate(names):
        if name in _NOISELESS:
            scale[j] = 0.0
    return values + draws * scale


def generate_dataset(
    out_dir: str | Path,
    fmt: str = "csv-native",
    payloads_kg: Sequence[float] = DEFAULT_PAYLOADS_KG,
    speeds_kmh: Sequence[float] = DEFAULT_SPEEDS_KMH,
    interval_s: float = 0.025,
    grade_deg: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
    *,
    vehicle: VehicleParams = TABLE1,
    params: ReferenceParams = DEFAULT_PARAMS,
    tare_kg: float = DEFAULT_TRAILER_TARE_KG,
    progress: Callable[[str, int, int], None] | None = None,
) -> dict[str, Any]:
    """Simulate every payload x speed and write one file per run plus ``manifest.json``.

    Parameters
    ----------
    out_dir
        Directory to write into (created if missing).
    fmt
        A :func:`model.formats.write_run` format (``"csv-native"``, ``"erd"``, ``"vs32"``, ...) or
        a CLI alias (``"csv"``, ``"erd"``, ``"vs"``).
    payloads_kg, speeds_kmh
        The grid; every combination is one run named ``BRmmsss``.
    interval_s, grade_deg, noise, seed, vehicle, params, tare_kg
        As :func:`simulate_braking`.
    progress
        Called as ``progress(stage, done, total)`` with stage ``"simulate"`` (samples) then
        ``"write"`` (files).

    Returns
    -------
    dict
        The manifest as written: ``{"generator": {...settings...}, "runs": [{"name", "file",
        "files", "format", "payload_kg", "speed_kmh"}, ...]}``.
    """
    from model.formats import write_run  # the formats package imports run; keep reference light

    fmt = FORMAT_ALIASES.get(fmt, fmt)
    if fmt not in _SUFFIX:
        raise ValueError(f"unknown format {fmt!r}; expected one of {', '.join([*FORMAT_ALIASES, *_SUFFIX])}")
    payloads = [float(x) for x in payloads_kg]
    speeds = [float(x) for x in speeds_kmh]
    cases = [BrakingCase(pl, sp) for pl in payloads for sp in speeds]
    names = [c.name for c in cases]  # raises ValueError for names the thesis scheme cannot carry
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate configurations: {', '.join(sorted({x for x in names if names.count(x) > 1}))}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    sim_progress = None if progress is None else (lambda d, t: progress("simulate", d, t))
    runs = simulate_braking(cases, vehicle=vehicle, params=params, tare_kg=tare_kg,
                            interval_s=interval_s, grade_deg=grade_deg, noise=noise, seed=seed,
                            progress=sim_progress)
    entries = []
    for i, (case, raw) in enumerate(zip(cases, runs, strict=True)):
        path = out / f"{case.name}{_SUFFIX[fmt]}"
        written = write_run(raw, path, fmt)
        entries.append({
            "name": case.name,
            "file": path.name,
            "files": [Path(w).name for w in written],
            "format": fmt,
            "payload_kg": case.payload_kg,
            "speed_kmh": case.speed_kmh,
        })
        if progress is not None:
            progress("write", i + 1, len(cases))
    manifest = {
        "generator": {
            "model": "hitchfit reference 12-DOF pitch-plane tractor-semitrailer",
            "format": fmt,
            "interval_s": interval_s,
            "duration_s": params.duration_s,
            "brake_onset_s": params.run_in_s,
            "grade_deg": grade_deg,
            "noise": noise,
            "seed": seed,
            "tare_kg": tare_kg,
            "payloads_kg": payloads,
            "speeds_kmh": speeds,
        },
        "runs": entries,
    }
    (out / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n", encoding="utf-8")
    return manifest


# --------------------------------------------------------------------------- realism figures

TABLE3_TRUCKSIM_RMS_N: dict[str, float] = {
    "BR10060": 3.232e4, "BR10080": 4.027e4, "BR10100": 4.558e4,
    "BR20060": 4.123e4, "BR20080": 5.524e4, "BR20100": 6.227e4,
    "BR30060": 4.429e4, "BR30080": 6.894e4, "BR30100": 8.044e4,
}
"""The TruckSim column of the thesis's Table 3: RMS of Fx_H over the 9 s after braking (N)."""


@dataclass(frozen=True)
class RealismFigures:
    """Measured figures of one simulated stop.

    Attributes
    ----------
    name
        Run name.
    peak_decel_g
        Largest deceleration of the tractor (``-min(Ax)``), g.
    stop_time_s
        From treadle application to the first sample at which the tractor's speed reaches zero.
    stopping_distance_m
        Distance the tractor's origin travels from treadle application to standstill.
    min_fx_h_N, max_fz_h_N
        Most negative ``Fx_H``; largest ``Fz_H``.
    rms_fx_h_N
        RMS of ``Fx_H`` over the 9 s after brake onset (``Pbk_Con`` above
        :data:`model.run.BRAKE_ONSET_FRACTION` of its peak, as :func:`model.run.build_run` finds it).
    static_fz_h_N
        ``Fz_H`` in the steady run-in (first sample).
    rest_axle_load_sum_N
        ``Fz_A1 + Fz_A2 + Fz_A3`` at the last sample.
    """

    name: str
    peak_decel_g: float
    stop_time_s: float
    stopping_distance_m: float
    min_fx_h_N: float
    max_fz_h_N: float
    rms_fx_h_N: float
    static_fz_h_N: float
    rest_axle_load_sum_N: float


def realism_figures(raw: RawRun, *, window_s: float = 9.0) -> RealismFigures:
    """Peak deceleration, stopping distance, hitch-force extremes and RMS of one run."""
    col = {name: raw.data[:, raw.names.index(name)] for name in
           ("Vx", "Ax", "Station", "Fx_H", "Fz_H", "Pbk_Con", "Fz_A1", "Fz_A2", "Fz_A3")}
    t = raw.time_s
    brake = col["Pbk_Con"]
    applied = int(np.argmax(brake > 0))
    t_apply = float(t[applied - 1]) if applied > 0 else float(t[0])
    onset = float(t[int(np.argmax(brake > BRAKE_ONSET_FRACTION * brake.max()))])
    vx = col["Vx"]
    after = np.flatnonzero((t > t_apply) & (vx <= 0.0))
    if after.size:
        k = int(after[0])
        # linear interpolation of the zero crossing between samples k-1 and k
        frac = vx[k - 1] / (vx[k - 1] - vx[k]) if vx[k - 1] != vx[k] else 1.0
        t_stop = float(t[k - 1] + frac * (t[k] - t[k - 1]))
        s_stop = float(np.interp(t_stop, t, col["Station"]))
    else:
        t_stop, s_stop = math.inf, math.nan
    s_apply = float(np.interp(t_apply, t, col["Station"]))
    window = (t >= onset - 1e-9) & (t <= onset + window_s + 1e-9)
    fxh = col["Fx_H"]
    return RealismFigures(
        name=raw.source.rsplit(".", 1)[0],
        peak_decel_g=float(-col["Ax"].min()),
        stop_time_s=t_stop - t_apply,
        stopping_distance_m=s_stop - s_apply,
        min_fx_h_N=float(fxh.min()),
        max_fz_h_N=float(col["Fz_H"].max()),
        rms_fx_h_N=float(np.sqrt(np.mean(fxh[window] ** 2))),
        static_fz_h_N=float(col["Fz_H"][0]),
        rest_axle_load_sum_N=float(col["Fz_A1"][-1] + col["Fz_A2"][-1] + col["Fz_A3"][-1]),
    )


def realism_table(runs: Sequence[RawRun]) -> str:
    """The realism figures of ``runs`` as a Markdown table, with Table 3's TruckSim RMS."""
    head = ("| run | peak decel (g) | stop from application (s) | stopping distance (m) | "
            "min Fx_H (kN) | max Fz_H (kN) | RMS Fx_H 9 s (kN) | Table 3 TruckSim (kN) | diff (%) | "
            "static Fz_H (kN) |")
    lines = [head, "|" + "---|" * 10]
    for raw in runs:
        f = realism_figures(raw)
        ref = TABLE3_TRUCKSIM_RMS_N.get(f.name)
        ref_s = f"{ref / 1e3:.2f}" if ref else "-"
        diff_s = f"{(f.rms_fx_h_N - ref) / ref * 100:+.1f}" if ref else "-"
        lines.append(
            f"| {f.name} | {f.peak_decel_g:.3f} | {f.stop_time_s:.2f} | {f.stopping_distance_m:.1f} | "
            f"{f.min_fx_h_N / 1e3:.1f} | {f.max_fz_h_N / 1e3:.1f} | {f.rms_fx_h_N / 1e3:.2f} | {ref_s} | "
            f"{diff_s} | {f.static_fz_h_N / 1e3:.2f} |"
        )
    return "\n".join(lines)



def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(
        prog="python -m model.reference",
        description="Simulate the nine thesis configurations and print their realism figures.",
    )
    parser.add_argument("--grade", type=float, default=0.0, help="road grade, deg (uphill +)")
    parser.add_argument("--interval", type=float, default=0.025, help="output interval, s")
    parser.add_argument("--fmvss", action="store_true",
                        help="also simulate the FMVSS 121 stops from 96.6 km/h (20 t and 30 t)")
    args = parser.parse_args(argv)
    cases = [(pl, sp) for pl in DEFAULT_PAYLOADS_KG for sp in DEFAULT_SPEEDS_KMH]
    runs = simulate_braking(cases, interval_s=args.interval, grade_deg=args.grade)
    print(realism_table(runs))
    print()
    static = [TABLE1.with_semitrailer_mass(DEFAULT_TRAILER_TARE_KG + pl).static_hitch_fz_N
              for pl in DEFAULT_PAYLOADS_KG]
    print("static F_zh from m2 g B2/(B2+C2): "
          + ", ".join(f"{pl / 1e3:g} t {fz / 1e3:.2f} kN" for pl, fz in zip(DEFAULT_PAYLOADS_KG, static, strict=True)))
    if args.fmvss:
        fm = simulate_braking([(20000.0, 96.56), (30000.0, 96.56)], interval_s=args.interval,
                              grade_deg=args.grade)
        for payload, raw in zip((20000, 30000), fm, strict=True):
            f = realism_figures(raw)
            print(f"FMVSS 121, {payload / 1e3:g} t cargo, 96.6 km/h: stopping distance "
                  f"{f.stopping_distance_m:.1f} m (limit 76.2 m), stop {f.stop_time_s:.2f} s, "
                  f"peak decel {f.peak_decel_g:.3f} g")
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
