"""Closed-loop tractor simulator: a hitch model in place of the semitrailer, for a swarm at once.

The equation-error fit evaluates a hitch model on the recorded motion. In use the model
*replaces* the semitrailer: its force moves the tractor, which changes the force. This module
runs that loop for every particle of a swarm and every run of a load case in one call over
``(particles, runs)``: the coefficients formed in numpy, the time loop compiled
(:mod:`model.loop_kernel`).

Mode ``tyre-forces``
--------------------
The tractor's recorded tyre longitudinal forces (the run's ``tyre_fx`` role: its wheels, never
the semitrailer's) drive its longitudinal motion; the coupling force is the model's::

    m1 a = F_tyre(t) - F_d(v) - m1 g sin(phi) - F_xh(v, x, a, S_br(t), F_zh)

with ``F_d = 0.5 rho Cd A1 v|v|`` (:mod:`model.vehicle`). The tyre channels are contact-patch
forces: TruckSim's, like the reference simulator's, already carry the rolling resistance (it acts
as a moment on the wheel, so a free-rolling tyre shows ``-Cr F_z``). Adding ``Cr`` times the
tractor's normal load again would count it twice, so it is an option (``rolling_resistance``)
for tyre channels that do not carry it, off by default. States: speed ``v`` and displacement
``x`` (0 at the first sample, as a run's). ``F_zh`` is the run's measured channel or the
load-transfer equation at the loop's own acceleration, as the model's ``fz_source`` says; other
model inputs (the brake signal) are the run's, open loop.

Integration
-----------
One step per sample, the implicit trapezoidal rule on ``v' = a``, ``x' = v`` with the
acceleration at the new sample solved from the force balance there::

    v[k+1] = v[k] + h/2 (a[k] + a[k+1]),   x[k+1] = x[k] + h/2 (v[k] + v[k+1])

Why this scheme:

- The inputs exist only at the samples. The trapezoid integrates an input that is linear between
  samples exactly, needs no value between samples, and is the rule :func:`model.run.build_run`
  uses for a run's displacement, so the loop and the record measure distance alike.
- It is A-stable and its stability region is exactly the left half-plane: the linearised discrete
  loop is stable if and only if the continuous one is, at any step. The ``stable`` flag therefore
  reports the coefficients, not the sample rate (an explicit scheme would flag a stiff but stable
  loop at 40 Hz; a backward-Euler step would damp a truly unstable one into looking stable).
- Second order, like the recorded channels' own sampling allows.

The new acceleration is the root of ``r(a) = m1 a - F_tyre + F_d(v(a)) + m1 g sin(phi) +
F_xh(v(a), x(a), a)``, with ``v(a)``, ``x(a)`` from the rule above.

Fast path (default): the model's loop form (:meth:`model.hitch.HitchModel.loop_form`), design
columns affine in the states in one block or two blended by ``w(a)``, is evaluated once per load
case at unit states (checked affine on the recorded states) and contracted with the swarm's
coefficients per chunk of samples in numpy; the time loop runs in the compiled kernel of
:mod:`model.loop_kernel`, per element and step: one block's balance is a quadratic in ``a`` (the
drag), solved in closed form; a (logistic) blend takes a scalar Newton iteration, with bisection
where a steep blend folds the balance. Output dynamics (the
``lagged`` model's lag) are carried as a state-space recursion per particle and run, its direct
feed-through keeping the step affine in ``a``. Generic path (``method="generic"``, the reference):
the model's design columns at every step, a secant per Newton step. ``docs/closed-loop.md``
compares them.

Mode ``brake-pressure``
-----------------------
The reference simulator's tractor driven by the run's brake signal, the model's force on the
coupling: :mod:`model.reference_tractor`.

At rest: when the speed crosses zero from above while the brake is applied (or the run has no
brake channel), the tractor stops there (the crossing interpolated within the step, so the
stopping distance is not quantised to a sample) and stays at rest while the brake is applied:
the brakes hold it (its displacement stays too), and the recorded tyre forces at rest are
reactions, not drivers.

Instability: a particle whose loop diverges (speed beyond 150 m/s, acceleration beyond
100 m/s^2, the run-reading limits of ``docs/limits.md``), whose force balance loses its mass
(``dr/da <= 0``: the coupling's acceleration term cancels the tractor's inertia) or whose
nonlinear solve does not converge is flagged per run and frozen at its last good state, so no
NaN or overflow arises. ``docs/closed-loop.md`` describes the loop and its limits.

Models with static nonlinear parameters inside their columns are not supported: :func:`prepare_loop`
refuses them with a clear message.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from model.errors import RunFormatError
from model.hitch.base import HitchModel, LoopForm
from model.hitch.lag import foh_realization, second_order_modes
from model.hitch.realization import discrete_filter
from model.load_transfer import AIR_DENSITY_KGM3, load_transfer_N, static_hitch_fz_N
from model.plausibility import LIMITS
from model.reference_params import ReferenceParams
from model.reference_tractor import tractor_setup
from model.run import BRAKE_ONSET_FRACTION, Run
from model.units import G0
from model.vehicle import DEFAULT_TRAILER_TARE_KG, TABLE1, VehicleParams, semitrailer_mass_kg

__all__ = [
    "MODES",
    "REASONS",
    "METHODS",
    "LoopInputs",
    "LoopResult",
    "load_kernel",
    "loop_lag",
    "prepare_loop",
    "replay_measured",
    "simulate_loop",
]

MODES = ("tyre-forces", "brake-pressure")
"""Input modes: the recorded tyre forces drive the tractor, or the reference simulator's tractor
(:mod:`model.reference_tractor`) is driven by the run's brake signal."""

REASONS = ("", "diverged", "no mass", "no convergence")
"""Why a particle's loop is unstable, by the codes of :attr:`LoopResult.reason` (0: stable)."""

_STATE_ROLES = ("speed", "accel", "displacement")
_SPEED_LIMIT = LIMITS["speed"]
_ACCEL_LIMIT = LIMITS["accel"]
_SECANT_STEP = 1.0  # m/s^2: exact for affine models, a fair secant over a braking's range else
_DRAG_ITERATIONS = 3
_NONLINEAR_ITERATIONS = 8
_BISECTIONS = 48  # 200 m/s^2 down to 1e-12 m/s^2
_RESIDUAL_TOLERANCE = 1e-6  # of m1 * 1 m/s^2


@dataclass(frozen=True, eq=False)
class LoopInputs:
    """The runs of one load case as the loop reads them, padded to a common length.

    Attributes
    ----------
    names
        Run names.
    n_samples
        ``(R,)`` samples of each run; past its end a run's inputs repeat its last sample.
    dt_s
        ``(R,)`` sample interval of each run.
    time_s
        ``(R, n)`` sample times.
    tyre_fx_N
        ``(R, n)`` the tractor's summed tyre longitudinal forces (zeros in mode
        ``brake-pressure`` when the runs have none: that mode computes its own).
    signals
        Role -> ``(R, n)`` for the open-loop roles the model reads (the brake signal), and the
        recorded ``speed``, ``accel``, ``displacement`` and ``hitch_fx`` (for comparison).
    hitch_fz_N
        ``(R, n)`` measured F_zh, or ``None`` when the model computes it by load transfer.
    fz_static_N, fz_gain
        ``(R,)`` load-transfer F_zh as ``fz_static - K2 fz_gain a`` (``None`` if measured).
    braked
        ``(R, n)`` whether the brake holds the tractor at rest at each sample.
    mass_kg, drag_coef, grade_force_N, rolling_coef
        Tractor mass, ``0.5 rho Cd A1``, ``m1 g sin(phi)`` and ``Cr`` (0 when off).
    grade_rad
        Road grade.
    """

    names: tuple[str, ...]
    n_samples: np.ndarray
    dt_s: np.ndarray
    time_s: np.ndarray
    tyre_fx_N: np.ndarray
    signals: dict[str, np.ndarray]
    hitch_fz_N: np.ndarray | None
    fz_static_N: np.ndarray | None
    fz_gain: np.ndarray | None
    braked: np.ndarray
    mass_kg: float
    drag_coef: float
    grade_force_N: float
    rolling_coef: float
    grade_rad: float
    coefficient_maps: np.ndarray | None = None
    """``(R, n_linear, k)``: per run, the model's linear coefficients to the run's (a model whose
    coefficients depend on the run, :attr:`model.hitch.LoopForm.coefficient_map`), else ``None``."""
    mode: str = "tyre-forces"
    tractor: Any = None
    """For mode ``brake-pressure``: the tractor of :mod:`model.reference_tractor`."""
    _cache: dict = field(default_factory=dict, repr=False)
    """A model's columns at unit states, per model (:func:`_tables_for`): set-up done once."""

    @property
    def n_runs(self) -> int:
        return len(self.names)

    @property
    def n_max(self) -> int:
        return int(self.tyre_fx_N.shape[1])


@dataclass(frozen=True, eq=False)
class LoopResult:
    """The closed loop of ``P`` particles over ``R`` runs (padded past each run's end).

    Attributes
    ----------
    speed_mps, displacement_m, accel_mps2, hitch_fx_N
        ``(P, R, n)`` the loop's tractor speed, displacement, acceleration and coupling force.
    stable
        ``(P, R)`` False where the loop diverged, lost its mass or did not converge.
    reason
        ``(P, R)`` index into :data:`REASONS` (0 for a stable loop).
    unstable_at_s
        ``(P, R)`` time of the first unstable sample, NaN for a stable loop.
    max_residual_N
        ``(P, R)`` largest force-balance residual of the stable samples (N); 0 in mode
        ``brake-pressure``, whose acceleration solves the tractor's balance at every step by
        construction (exactly for an affine force, to 1e-9 m1 for a blend in that mode, else flagged).
    inputs
        What the loop read.
    """

    speed_mps: np.ndarray
    displacement_m: np.ndarray
    accel_mps2: np.ndarray
    hitch_fx_N: np.ndarray
    stable: np.ndarray
    reason: np.ndarray
    unstable_at_s: np.ndarray
    max_residual_N: np.ndarray
    inputs: LoopInputs

    def reason_text(self, particle: int, run: int) -> str:
        """Why the loop of ``particle`` on run number ``run`` is unstable (``""`` if it is not)."""
        return REASONS[int(self.reason[particle, run])]


def _check_model(model: HitchModel) -> None:
    """Refuse a model the loop cannot run at all (before any run is read)."""
    if model.loop_form() is None or model.n_static_nonlinear:
        names = [p.name for p in model._static_nonlinear_parameters()]
        raise ValueError(
            f"hitch model {model.name!r} has static nonlinear parameters ({', '.join(names)}) "
            "inside its design columns; the closed loop runs models whose columns are affine in "
            "the tractor's states (every catalogue model)")


def _check_generic(model: HitchModel) -> None:
    """What the generic per-step path (the reference) cannot run."""
    form = model.loop_form()
    if model.n_dynamic or model.n_static_nonlinear or (
            form is not None and form.coefficient_map is not None):
        raise ValueError(
            f"hitch model {model.name!r}: the generic per-step closed loop runs static models "
            "with fixed coefficients only (output dynamics and run-dependent coefficients need "
            "the loop form, whose columns must be affine in the states)")


def _pad(arrays: Sequence[np.ndarray], n: int) -> np.ndarray:
    out = np.empty((len(arrays), n))
    for i, a in enumerate(arrays):
        out[i, : a.shape[0]] = a
        out[i, a.shape[0]:] = a[-1]
    return out


def prepare_loop(
    runs: Sequence[Run],
    model: HitchModel | None = None,
    *,
    mode: str = "tyre-forces",
    vehicle: VehicleParams | None = None,
    grade_deg: float | None = None,
    trailer_tare_kg: float | None = None,
    rolling_resistance: bool = False,
    air_density_kgpm3: float = AIR_DENSITY_KGM3,
    reference_params: ReferenceParams | None = None,
) -> LoopInputs:
    """Read what the loop needs from ``runs`` (one load case), once for many swarm evaluations.

    Parameters
    ----------
    runs
        The runs; each needs the ``tyre_fx`` and ``speed`` roles, and what ``model`` reads
        besides the tractor's motion (its brake signal; F_zh when measured, the payload when
        computed).
    model
        The hitch model, or ``None`` for the measured ``hitch_fx`` (:func:`replay_measured`).
    mode
        One of :data:`MODES`.
    vehicle
        The tractor's mass, drag area and ``Cr``; default the model's vehicle (thesis Table 1).
    grade_deg
        Road grade, uphill positive; default the model's (0 without one).
    trailer_tare_kg
        Semitrailer tare for the load-transfer F_zh; default the model's.
    rolling_resistance
        Add ``Cr`` times the tractor's normal load (``m1 g cos(phi) + F_zh``) against the motion;
        off because tyre force channels already carry it (module docstring).
    air_density_kgpm3
        For the drag (mode ``tyre-forces``; the tractor of ``brake-pressure`` takes
        ``reference_params``'s).
    reference_params
        Mode ``brake-pressure``: the tractor's suspension, tyres, brakes and step
        (:class:`model.reference_params.ReferenceParams`, default its calibrated values).

    Raises
    ------
    RunFormatError
        A run lacks a channel the loop needs (named), or a payload for the load-transfer F_zh.
    ValueError
        An unknown mode, no runs, or a model the loop does not support.
    """
    if mode not in MODES:
        raise ValueError(f"closed-loop mode must be one of {', '.join(MODES)}, not {mode!r}")
    runs = list(runs)
    if not runs:
        raise ValueError("no runs for the closed loop")
    if model is not None:
        _check_model(model)
    veh = vehicle or (model.vehicle if model is not None else TABLE1)
    grade = math.radians(grade_deg if grade_deg is not None
                         else (model.grade_deg if model is not None else 0.0))
    tare = (trailer_tare_kg if trailer_tare_kg is not None
            else (model.trailer_tare_kg if model is not None else DEFAULT_TRAILER_TARE_KG))
    open_roles: list[str] = []
    load_transfer = model is not None and model.uses_load_transfer
    if model is not None:
        open_roles = [r for r in model._column_roles() if r not in _STATE_ROLES]
    brake_mode = mode == "brake-pressure"
    for run in runs:
        run.require("speed", *open_roles, *(("brake",) if brake_mode else ("tyre_fx",)))
        if model is None:
            run.require("hitch_fx", *(("hitch_fz",) if brake_mode else ()))
        elif not load_transfer:
            run.require("hitch_fz")
        elif run.payload_kg is None:
            raise RunFormatError(
                "the load-transfer F_zh needs the semitrailer mass (tare + payload) but the run "
                "has no payload: give payload_kg or name the run BRmmsss", source=run.raw.source)
    n = max(r.n_samples for r in runs)
    signals = {role: _pad([r.signal(role) for r in runs], n) for role in open_roles}
    for role in ("speed", "accel", "displacement", "hitch_fx"):
        if all(getattr(r, r._ROLE_FIELDS[role]) is not None for r in runs):
            signals.setdefault(role, _pad([r.signal(role) for r in runs], n))
    fz = fz_static = fz_gain = None
    if load_transfer:
        trailers = [veh.with_semitrailer_mass(semitrailer_mass_kg(r.payload_kg, tare)) for r in runs]
        fz_static = np.array([float(static_hitch_fz_N(t, grade)) for t in trailers])
        fz_gain = np.array([float(load_transfer_N(t, 1.0, K2=1.0)) for t in trailers])
    elif model is not None or brake_mode or (rolling_resistance
                                             and all(r.hitch_fz_N is not None for r in runs)):
        fz = _pad([r.signal("hitch_fz") for r in runs], n)
    if rolling_resistance and fz is None and fz_static is None:
        raise RunFormatError("rolling resistance needs F_zh: the runs have no hitch_fz channel",
                             source=runs[0].raw.source)
    braked = np.ones((len(runs), n), dtype=bool)
    for i, r in enumerate(runs):
        if r.brake_MPa is not None and float(np.max(r.brake_MPa)) > 0:
            b = r.brake_MPa > BRAKE_ONSET_FRACTION * float(np.max(r.brake_MPa))
            braked[i, : b.shape[0]] = b
            braked[i, b.shape[0]:] = b[-1]
    tractor = None
    if brake_mode:
        tractor = tractor_setup(runs, veh, reference_params, n)
    maps = None
    form = model.loop_form() if model is not None else None
    if form is not None and form.coefficient_map is not None:
        maps = np.stack([np.asarray(form.coefficient_map(r), dtype=np.float64) for r in runs])
    return LoopInputs(
        names=tuple(r.name for r in runs),
        n_samples=np.array([r.n_samples for r in runs]),
        dt_s=np.array([r.dt_s for r in runs]),
        time_s=_pad([r.time_s for r in runs], n),
        tyre_fx_N=(_pad([r.signal("tyre_fx") for r in runs], n)
                   if all(r.tyre_fx_N is not None for r in runs) else np.zeros((len(runs), n))),
        signals=signals,
        hitch_fz_N=fz,
        fz_static_N=fz_static,
        fz_gain=fz_gain,
        braked=braked,
        mass_kg=float(veh.m1_kg),
        drag_coef=0.5 * air_density_kgpm3 * veh.Cd * veh.A1_m2,
        grade_force_N=float(veh.m1_kg * G0 * math.sin(grade)),
        rolling_coef=float(veh.Cr) if rolling_resistance else 0.0,
        grade_rad=grade,
        coefficient_maps=maps,
        mode=mode,
        tractor=tractor,
    )


class _ModelForce:
    """F_xh of a hitch model at the loop's states, ``(P, R)`` per call."""

    def __init__(self, model: HitchModel, theta: np.ndarray, inp: LoopInputs) -> None:
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.shape[1] != model.n_params:
            raise ValueError(f"model {model.name!r} has {model.n_params} parameters "
                             f"{list(model.param_names)}, got theta of shape {theta.shape}")
        self.model, self.inp = model, inp
        self.P, self.R = theta.shape[0], inp.n_runs
        self.lin = theta[:, model.linear_index]
        self.k2 = None
        if model.uses_load_transfer:
            _, self.k2 = model.split_nonlinear(theta[:, model.nonlinear_index])
        self.roles = model._column_roles()
        self.affine = self._probe_affine()

    def fz(self, a: np.ndarray, k: int) -> np.ndarray:
        inp = self.inp
        if inp.hitch_fz_N is not None:
            return np.broadcast_to(inp.hitch_fz_N[:, k], (self.P, self.R))
        return inp.fz_static_N[None, :] - self.k2[:, None] * inp.fz_gain[None, :] * a

    def __call__(self, v: np.ndarray, x: np.ndarray, a: np.ndarray, k: int) -> np.ndarray:
        shape = (self.P, self.R)
        state = {"speed": v, "accel": a, "displacement": x}
        signals = {role: np.ascontiguousarray(np.broadcast_to(
            state[role] if role in state else self.inp.signals[role][:, k], shape)).ravel()
            for role in self.roles}
        fz = np.ascontiguousarray(np.broadcast_to(self.fz(a, k), shape)).ravel()
        cols = self.model._columns(signals, fz).reshape(self.P, self.R, -1)
        return np.einsum("prk,pk->pr", cols, self.lin)

    def _probe_affine(self) -> bool:
        """Whether F_xh is affine along the solve's path at a few samples of every run."""
        inp = self.inp
        if "speed" not in inp.signals:
            return False
        for k in sorted({0, inp.n_max // 2, inp.n_max - 1}):
            v = np.broadcast_to(inp.signals["speed"][:, k], (self.P, self.R))
            x = np.broadcast_to(inp.signals["displacement"][:, k], (self.P, self.R))
            f = [self(v + 0.01 * s, x + 1e-4 * s, np.full((self.P, self.R), s), k)
                 for s in (-3.0, 0.0, 3.0)]
            curve = np.abs(f[0] + f[2] - 2.0 * f[1])
            scale = np.abs(f[0]) + np.abs(f[1]) + np.abs(f[2]) + 1.0
            if np.any(curve > 1e-9 * scale):
                return False
        return True


class _MeasuredForce:
    """The run's recorded F_xh, whatever the loop's state (one particle)."""

    affine = True

    def __init__(self, inp: LoopInputs) -> None:
        self.inp, self.P = inp, 1
        self.fxh = inp.signals["hitch_fx"]

    def fz(self, a: np.ndarray, k: int) -> np.ndarray:
        return self.inp.hitch_fz_N[None, :, k]

    def __call__(self, v, x, a, k):
        return np.broadcast_to(self.fxh[None, :, k], v.shape)


def _run_loop(force, inp: LoopInputs) -> LoopResult:
    P, R, n = force.P, inp.n_runs, inp.n_max
    m = inp.mass_kg
    cd, cr = inp.drag_coef, inp.rolling_coef
    normal_static = m * G0 * math.cos(inp.grade_rad)
    outer = 1 if force.affine else _NONLINEAR_ITERATIONS
    tol = _RESIDUAL_TOLERANCE * m

    out_v = np.empty((P, R, n))
    out_x = np.empty((P, R, n))
    out_a = np.empty((P, R, n))
    out_f = np.empty((P, R, n))
    reason = np.zeros((P, R), dtype=np.int8)
    unstable_at = np.full((P, R), np.nan)
    max_res = np.zeros((P, R))

    def resistances(vv, aa, k):
        drag = cd * vv * np.abs(vv)
        d_drag = 2.0 * cd * np.abs(vv)
        if cr:
            rr = cr * (normal_static + force.fz(aa, k)) * np.sign(vv)
            drag = drag + rr
        return drag, d_drag

    def solve(v0, x0, a0, h, k, active):
        """Acceleration at sample k with v = v0 + h/2 (a0 + a), x = x0 + h/2 (v0 + v)."""
        hv = 0.5 * h[None, :]
        hx = hv * hv
        tyre = inp.tyre_fx_N[None, :, k]

        def residual(a):
            vv, xx = v0 + hv * (a0 + a), x0 + hv * (2.0 * v0 + hv * (a0 + a))
            f = force(vv, xx, a, k)
            return m * a - tyre + resistances(vv, a, k)[0] + inp.grade_force_N + f, f

        a = a0.copy()
        bad = np.zeros((P, R), dtype=bool)
        # a converged element keeps its value while others iterate: the result of a particle
        # does not depend on the swarm it is evaluated in
        done = np.zeros((P, R), dtype=bool)
        for _ in range(outer):
            a_start = a
            va, xa = v0 + hv * (a0 + a), x0 + hv * (2.0 * v0 + hv * (a0 + a))
            f0 = force(va, xa, a, k)
            slope = (force(va + hv * _SECANT_STEP, xa + hx * _SECANT_STEP, a + _SECANT_STEP, k)
                     - f0) / _SECANT_STEP
            a_lin = a
            bad = np.zeros((P, R), dtype=bool)
            for _ in range(_DRAG_ITERATIONS):
                vv = v0 + hv * (a0 + a)
                drag, d_drag = resistances(vv, a, k)
                r = m * a - tyre + drag + inp.grade_force_N + f0 + slope * (a - a_lin)
                dr = m + d_drag * hv + slope
                bad |= ~(dr > 1e-3 * m)
                a = np.where(bad, a, a - r / np.where(bad, 1.0, dr))
            a = np.where(done, a_start, a)
            r, f = residual(a)
            res = np.abs(r)
            done |= (res <= tol) & ~bad
            if force.affine or not np.any(active & ~done):
                break
        if not force.affine:
            # A blend can fold the force balance (dr/da < 0 somewhere): Newton cannot follow it,
            # bisection over the plausible accelerations still finds a root.
            need = active & ((res > tol) | bad)
            if np.any(need):
                lo = np.full((P, R), -_ACCEL_LIMIT)
                hi = np.full((P, R), _ACCEL_LIMIT)
                r_lo, _ = residual(lo)
                r_hi, _ = residual(hi)
                bracketed = need & (r_lo < 0) & (r_hi > 0)
                for _ in range(_BISECTIONS):
                    mid = 0.5 * (lo + hi)
                    r_mid, _ = residual(mid)
                    lo = np.where(r_mid < 0, mid, lo)
                    hi = np.where(r_mid < 0, hi, mid)
                a = np.where(bracketed, 0.5 * (lo + hi), a)
                r, f = residual(a)
                res = np.where(bracketed, 0.0, np.abs(r))  # a root to the bisection's width
                bad = np.where(bracketed, False, bad)
        return a, f, res, bad

    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        speed0 = inp.signals["speed"][:, 0]
        v = np.broadcast_to(speed0, (P, R)).copy()
        x = np.zeros((P, R))
        active = np.ones((P, R), dtype=bool)
        stopped = np.zeros((P, R), dtype=bool)
        zero_h = np.zeros(R)
        a, f, res, bad = solve(v, x, np.zeros((P, R)), zero_h, 0, active)
        reason[bad] = 2
        unstable_at[bad] = np.broadcast_to(inp.time_s[:, 0], (P, R))[bad]
        active &= ~bad
        for k in range(n):
            if k > 0:
                h = np.where(k < inp.n_samples, inp.dt_s, 0.0)
                a_new, f_new, res, bad = solve(v, x, a, h, k, active)
                v_new = v + 0.5 * h[None, :] * (a + a_new)
                # stop: speed crosses zero from above while the brakes hold the tractor
                held = inp.braked[None, :, k]
                crossing = (v > 0) & (v_new <= 0) & held & ~stopped
                frac = np.where(crossing, v / np.where(crossing, v - v_new, 1.0), 1.0)
                # a tractor held at rest does not creep: its displacement stays
                still = stopped & held
                x_new = np.where(crossing, x + 0.5 * v * frac * h[None, :],
                                 np.where(still, x, x + 0.5 * h[None, :] * (v + v_new)))
                stopped = still | crossing
                if np.any(stopped):
                    f_rest = force(np.zeros((P, R)), x_new, np.zeros((P, R)), k)
                    a_new = np.where(stopped, 0.0, a_new)
                    v_new = np.where(stopped, 0.0, v_new)
                    f_new = np.where(stopped, f_rest, f_new)
                    res = np.where(stopped, 0.0, res)
                    bad = bad & ~stopped
                diverged = ~(np.isfinite(v_new) & np.isfinite(a_new) & np.isfinite(x_new)
                             & (np.abs(v_new) <= _SPEED_LIMIT) & (np.abs(a_new) <= _ACCEL_LIMIT))
                failed = (res > tol) & ~diverged & ~bad & (not force.affine)
                newly = active & (diverged | bad | failed)
                reason[newly & diverged] = 1
                reason[newly & bad & ~diverged] = 2
                reason[newly & failed] = 3
                unstable_at[newly] = inp.time_s[np.nonzero(newly)[1], k]
                active &= ~newly
                # frozen particles keep their last good state: nothing grows or overflows
                v = np.where(active, v_new, v)
                x = np.where(active, x_new, x)
                a = np.where(active, a_new, a)
                f = np.where(active, f_new, f)
            max_res = np.where(active, np.maximum(max_res, res), max_res)
            out_v[:, :, k], out_x[:, :, k], out_a[:, :, k], out_f[:, :, k] = v, x, a, f
    return LoopResult(out_v, out_x, out_a, out_f, reason == 0, reason, unstable_at, max_res, inp)


# ----------------------------------------------------------------------------- fast path

_CHUNK = 256  # samples whose coefficients are formed at once: bounded memory at 1 kHz
_CHUNK_BYTES = 16 << 20  # the compiled loop's chunks: as many samples as fit in this
_NEWTON_MAX = 12
_STATE_PROBES = ("speed", "displacement", "accel")
_AFFINE_TOLERANCE = 1e-9


@dataclass(frozen=True, eq=False)
class _FormTables:
    """A loop form's columns at unit states, every sample of every run.

    ``base`` ``(R, n, m)`` at zero speed, displacement, acceleration and F_zh; ``unit[s]`` the
    change per unit of state ``s`` (``"speed"``, ``"displacement"``, ``"accel"``, ``"fz"``),
    exact because the columns are affine (checked on the recorded states): ``(R, n, m)``, or
    ``(1, 1, m)`` when it is the same on every sample (:func:`_samples` slices either).
    """

    base: np.ndarray
    unit: dict[str, np.ndarray]
    affine: bool
    stacked: dict = field(default_factory=dict, repr=False)
    """By F_zh source, the tables the compiled loop's coefficients are contracted from
    (:func:`_stacked_tables`), made on second use (a swarm's next evaluation)."""
    used: set = field(default_factory=set, repr=False)
    """F_zh sources these tables were contracted for once already."""


def _samples(X: np.ndarray, k0: int, k1: int) -> np.ndarray:
    """Samples ``k0:k1`` of a table, ``(R, n, m)`` or one constant row ``(1, 1, m)``."""
    return X if X.shape[1] == 1 else X[:, k0:k1]


def _stacked_tables(t: _FormTables, inp: LoopInputs) -> tuple[np.ndarray, np.ndarray | None]:
    """``(R, 4, n, m)`` columns of the force's ``c0, cv, cx, ca`` (F_zh folded in: the measured
    channel, or the load transfer's static part) and, for the load transfer, the ``(R, n, m)``
    F_zh columns whose ``-K2 gain a`` part depends on the particle; once per load case, so a
    swarm evaluation contracts them with the coefficients in one matrix product per run."""
    key = "measured" if inp.hitch_fz_N is not None else "load-transfer"
    out = t.stacked.get(key)
    if out is None:
        R, n, m = t.base.shape
        S = np.zeros((R, 4, n, m))
        if inp.hitch_fz_N is not None:
            S[:, 0] = t.base + t.unit["fz"] * inp.hitch_fz_N[:, :, None]
            F = None
        else:
            S[:, 0] = t.base + t.unit["fz"] * inp.fz_static_N[:, None, None]
            F = t.unit["fz"]
        for i, state in ((1, "speed"), (2, "displacement"), (3, "accel")):
            if state in t.unit:
                S[:, i] = t.unit[state]
        out = t.stacked[key] = (S, F)
    return out


_AFFINE_CHECK_ROWS = 8192
"""Samples (spread evenly over every run) at which a loop form is checked to be affine."""


def _form_tables(form: LoopForm, inp: LoopInputs) -> _FormTables:
    R, n = inp.n_runs, inp.n_max
    rows = R * n
    open_sig = {role: inp.signals[role].reshape(rows) for role in form.roles
                if role not in _STATE_ROLES}

    def cols(state: dict[str, np.ndarray | float], fz: np.ndarray | float,
             at: np.ndarray | None = None) -> np.ndarray:
        """The columns at ``state`` on every sample, ``(R, n, m)``, or on the rows ``at``."""
        k = rows if at is None else at.size
        sig = {role: (v if at is None else v[at]) for role, v in open_sig.items()}
        for role in _STATE_ROLES:
            if role in form.roles:
                sig[role] = np.broadcast_to(np.asarray(state.get(role, 0.0), dtype=np.float64),
                                            (k,)).copy()
        out = np.asarray(form.columns(sig, np.broadcast_to(np.asarray(fz, dtype=np.float64),
                                                           (k,)).copy()), dtype=np.float64)
        return out.reshape(R, n, -1) if at is None else out.reshape(k, -1)

    at = np.arange(0, rows, max(1, rows // _AFFINE_CHECK_ROWS))
    base = cols({}, 0.0)
    base_at = base.reshape(rows, -1)[at]

    def change(state: dict[str, float], fz: float) -> np.ndarray:
        """The columns' change from ``base`` at a unit state: ``(1, 1, m)`` when it is the same
        on every checked sample (a column whose multiplier of the state is a constant, as in
        every catalogue model: then the tables of a 1 kHz load case are its base alone),
        else ``(R, n, m)``."""
        d = cols(state, fz, at) - base_at
        if np.array_equal(d, np.broadcast_to(d[:1], d.shape)):
            return d[:1].reshape(1, 1, -1)
        return cols(state, fz) - base

    unit = {s: change({s: 1.0}, 0.0) for s in _STATE_PROBES if s in form.roles}
    unit["fz"] = change({}, 1.0)
    # Affine, not merely linear along each axis: the columns at the recorded states (all at once,
    # so a product of two states shows) must be the sum of the unit changes. Checked on samples
    # spread over every run (a structural property of the columns; checking all of them at 1 kHz
    # cost as much as the loop tables themselves).
    affine = True
    recorded = {s: inp.signals[s].reshape(rows) for s in _STATE_PROBES
                if s in form.roles and s in inp.signals}
    if len(recorded) == len([s for s in _STATE_PROBES if s in form.roles]):
        fz_rec = (inp.hitch_fz_N if inp.hitch_fz_N is not None
                  else inp.fz_static_N[:, None] - inp.fz_gain[:, None] * inp.signals.get(
                      "accel", np.zeros((R, n)))).reshape(rows)[at]
        flat = {s: (u.reshape(1, -1) if u.shape[1] == 1 else u.reshape(rows, -1)[at])
                for s, u in unit.items()}
        for scale in (1.0, -0.7):
            state = {s: scale * v[at] for s, v in recorded.items()}
            fz = 1.3 * scale * fz_rec
            direct = cols(state, fz, at)
            composed = base_at + flat["fz"] * fz[:, None]
            for s, v in state.items():
                composed = composed + flat[s] * v[:, None]
            size = np.abs(direct) + np.abs(composed) + 1.0
            if np.any(np.abs(direct - composed) > _AFFINE_TOLERANCE * size):
                affine = False
                break
    else:
        affine = False
    return _FormTables(base, unit, affine)


def _tables_for(model: HitchModel, form: LoopForm, inp: LoopInputs) -> _FormTables:
    key = (type(model).__module__, type(model).__qualname__, model.name, repr(model))
    cached = inp._cache.get(key)
    if cached is None:
        cached = _form_tables(form, inp)
        inp._cache[key] = cached
    return cached


@dataclass(frozen=True, eq=False)
class _Lag:
    """Output dynamics per (particle, run) as ``y = u0 + C s + D (u - u0)``, ``s <- A s + B (u - u0)``."""

    A: np.ndarray  # (P, R, r, r)
    B: np.ndarray  # (P, R, r)
    C: np.ndarray  # (P, R, r)
    D: np.ndarray  # (P, R)

    @property
    def order(self) -> int:
        return int(self.B.shape[-1])


def loop_lag(model: HitchModel, theta_dyn: np.ndarray, dt_s: np.ndarray) -> _Lag | None:
    """The state-space recursion of ``model``'s output dynamics per particle and run interval.

    ``lagged`` (any model with ``response_lag``, or wrapping one as ``base``): the lag's
    first-order-hold two-state realisation (:func:`model.hitch.lag.foh_realization`), the same
    discretisation as its step kernel; ``tau = 0`` is no lag (``D = 1``). Another model with
    dynamics: the eigensystem realisation of its step kernel
    (:func:`model.hitch.realization.discrete_filter`, per particle: slower).

    Parameters
    ----------
    model
        The hitch model.
    theta_dyn
        ``(P, n_dynamic)`` values of its dynamic parameters.
    dt_s
        ``(R,)`` the interval each run's recursion steps at.

    Returns
    -------
    _Lag or None
        ``y = u0 + C s + D (u - u0)``, ``s <- A s + B (u - u0)`` per particle and run, at rest
        in steady state with the first sample's static force ``u0``; ``None`` for a static model.
    """
    if not model.n_dynamic:
        return None
    theta_dyn = np.atleast_2d(np.asarray(theta_dyn, dtype=np.float64))
    P, R = theta_dyn.shape[0], dt_s.size
    # a model that wraps a lagged one (one model across payloads) carries its lag unchanged
    lagger = next((mm for mm in (model, getattr(model, "base", None))
                   if mm is not None and hasattr(mm, "response_lag")), None)
    if lagger is not None:
        tau, zeta = lagger.response_lag(theta_dyn)
        r = 2
        A = np.zeros((P, R, r, r))
        B = np.zeros((P, R, r))
        C = np.zeros((P, R, r))
        D = np.ones((P, R))
        lagging = tau > 0
        if lagging.any():
            wn = 2.0 * zeta[lagging] / tau[lagging]
            for dt in np.unique(dt_s):
                runs = dt_s == dt
                real = foh_realization(wn, zeta[lagging], float(dt))
                c, ws = second_order_modes(wn, zeta[lagging], np.array([float(dt)]))
                c, ws, z = c[:, 0], ws[:, 0], zeta[lagging]
                Am = np.empty((c.size, 2, 2))
                Am[:, 0, 0], Am[:, 0, 1] = c + ws * z, ws
                Am[:, 1, 0], Am[:, 1, 1] = -ws, c - ws * z
                idx = np.ix_(np.flatnonzero(lagging), np.flatnonzero(runs))
                A[idx] = Am[:, None]
                B[idx] = real.B[:, None]
                C[idx] = np.array([1.0, 0.0])
                D[idx] = real.D[:, None]
        return _Lag(A, B, C, D)
    filters = {}
    for dt in np.unique(dt_s):
        filters[float(dt)] = [discrete_filter(model, theta_dyn[p], float(dt), 4096)
                              for p in range(P)]
    r = max(f.order for fs in filters.values() for f in fs)
    A = np.zeros((P, R, r, r))
    B = np.zeros((P, R, r))
    C = np.zeros((P, R, r))
    D = np.zeros((P, R))
    for j, dt in enumerate(dt_s):
        for p, f in enumerate(filters[float(dt)]):
            q = f.order
            A[p, j, :q, :q], B[p, j, :q], C[p, j, :q], D[p, j] = f.A, f.B, f.C, f.D
    return _Lag(A, B, C, D)


class _FastForce:
    """A model's coupling force in its loop form, for a swarm: coefficients per sample and block.

    ``coefficients(k0, k1)`` gives, per block, ``(c0, cv, cx, ca)`` of shape ``(k1 - k0, P, R)``:
    the block's static force is ``c0 + cv v + cx x + ca a`` at samples ``k0..k1-1``, F_zh folded in
    (the measured channel, or the load transfer ``fz_static - K2 gain a``, affine in ``a``).
    """

    def __init__(self, model: HitchModel, form: LoopForm, tables: _FormTables, theta: np.ndarray,
                 inp: LoopInputs, dt_lag_s: np.ndarray | None = None) -> None:
        self.model, self.form, self.tables, self.inp = model, form, tables, inp
        self.blend = form.weight
        self.P, self.R = theta.shape[0], inp.n_runs
        lin = theta[:, model.linear_index]
        if form.coefficient_map is not None:
            if inp.coefficient_maps is None:
                raise ValueError(f"model {model.name!r} has run-dependent coefficients: prepare "
                                 "the loop inputs with this model (prepare_loop(runs, model))")
            width = max(int(idx.max()) for idx in form.blocks) + 1
            if inp.coefficient_maps.shape[1:] != (lin.shape[1], width):
                raise ValueError(f"the loop inputs were prepared for another model than "
                                 f"{model.name!r} (its run coefficients do not fit)")
            lin_r = np.einsum("pk,rkj->prj", lin, inp.coefficient_maps)
        else:
            lin_r = lin[:, None, :]
        self.blocks = [np.ascontiguousarray(np.broadcast_to(lin_r[:, :, idx], (self.P, self.R,
                                                                             idx.size)))
                       for idx in form.blocks]
        # the same coefficients on every run: one matrix product over all runs and samples
        self.shared = (None if form.coefficient_map is not None else
                       [np.ascontiguousarray(lin[:, idx].T) for idx in form.blocks])
        self.k2 = None
        if model.uses_load_transfer:
            _, self.k2 = model.split_nonlinear(theta[:, model.nonlinear_index])
        self.lag = loop_lag(model, theta[:, model.nonlinear_index[: model.n_dynamic]]
                            if model.n_dynamic else np.empty((self.P, 0)),
                            inp.dt_s if dt_lag_s is None else dt_lag_s)

    def fz_terms(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """F_zh of the load transfer as ``Fz0 (R,) + Fz1 (P, R) a`` (``None`` when measured)."""
        if self.k2 is None:
            return None, None
        return self.inp.fz_static_N, -self.k2[:, None] * self.inp.fz_gain[None, :]

    def coefficients(self, k0: int, k1: int) -> list[tuple[np.ndarray, ...]]:
        t = self.tables
        out = []
        zero = np.zeros((k1 - k0, self.P, self.R))
        for L in self.blocks:
            Lt = L.transpose(1, 2, 0)   # (R, m, P): one batched product per run

            def c(X, Lt=Lt):
                return np.ascontiguousarray(np.broadcast_to(
                    np.matmul(_samples(X, k0, k1), Lt).transpose(1, 2, 0),
                    (k1 - k0, self.P, self.R)))
            c0 = c(t.base)
            cv = c(t.unit["speed"]) if "speed" in t.unit else zero
            cx = c(t.unit["displacement"]) if "displacement" in t.unit else zero
            ca = c(t.unit["accel"]) if "accel" in t.unit else zero.copy()
            cf = c(t.unit["fz"])
            if self.k2 is None:
                c0 = c0 + cf * self.inp.hitch_fz_N[:, k0:k1].T[:, None, :]
            else:
                c0 = c0 + cf * self.inp.fz_static_N[None, None, :]
                ca = ca - cf * (self.k2[:, None] * self.inp.fz_gain[None, :])[None]
            out.append((c0, cv, cx, ca))
        return out

    @property
    def n_blocks(self) -> int:
        return len(self.blocks)

    def coefficient_array(self, k0: int, k1: int) -> np.ndarray:
        """The coefficients of :meth:`coefficients` as one ``(blocks, R, 4, k1 - k0, P)`` array
        (``c0, cv, cx, ca``), the layout the compiled kernel reads: one matrix product per block
        and run."""
        t = self.tables
        key = "measured" if self.inp.hitch_fz_N is not None else "load-transfer"
        if key not in t.stacked and key not in t.used:
            # A single loop (a report's closed-loop scores) contracts the tables as they are:
            # stacking them costs a copy four times their size, worth it only for a swarm that
            # contracts them again at every iteration.
            t.used.add(key)
            return self._coefficients_direct(k0, k1)
        S, F = _stacked_tables(t, self.inp)
        R, P, kc, m = self.R, self.P, k1 - k0, S.shape[-1]
        X = (S if (k0, k1) == (0, S.shape[2]) else np.ascontiguousarray(S[:, :, k0:k1]))
        X = X.reshape(R, 4 * kc, m)
        out = np.empty((len(self.blocks), R, 4, kc, P))
        for b, L in enumerate(self.blocks):
            if self.shared is not None:
                Lt = self.shared[b]                                # (m, P)
                np.matmul(X.reshape(R * 4 * kc, m), Lt, out=out[b].reshape(R * 4 * kc, P))
            else:
                Lt = np.ascontiguousarray(L.transpose(1, 2, 0))   # (R, m, P)
                np.matmul(X, Lt, out=out[b].reshape(R, 4 * kc, P))
            if F is not None:
                out[b, :, 3] -= np.matmul(_samples(F, k0, k1), Lt) * (
                    self.k2[None, None, :] * self.inp.fz_gain[:, None, None])
        return out


    def _coefficients_direct(self, k0: int, k1: int) -> np.ndarray:
        """:meth:`coefficient_array` contracted table by table, without the stacked copy."""
        t, inp = self.tables, self.inp
        R, P, kc = self.R, self.P, k1 - k0
        out = np.zeros((len(self.blocks), R, 4, kc, P))
        tables = (t.base, t.unit.get("speed"), t.unit.get("displacement"), t.unit.get("accel"))
        for b, L in enumerate(self.blocks):
            Lt = (self.shared[b] if self.shared is not None
                  else np.ascontiguousarray(L.transpose(1, 2, 0)))   # (m, P) or (R, m, P)
            for i, X in enumerate(tables):
                if X is not None:
                    out[b, :, i] = np.matmul(_samples(X, k0, k1), Lt)
            cf = np.matmul(_samples(t.unit["fz"], k0, k1), Lt)       # (R or 1, kc or 1, P)
            if inp.hitch_fz_N is not None:
                out[b, :, 0] += cf * inp.hitch_fz_N[:, k0:k1, None]
            else:
                out[b, :, 0] += cf * inp.fz_static_N[:, None, None]
                out[b, :, 3] -= cf * (self.k2[None, None, :] * inp.fz_gain[:, None, None])
        return out


def _logistic_width(form: LoopForm) -> float | None:
    """``1 / width`` of a loop form's blend when it declares it the logistic the compiled kernel
    evaluates (``LoopForm.logistic_width_mps2``); ``None`` for any other weight."""
    width = form.logistic_width_mps2
    if form.weight is None or width is None:
        return None
    if not (width > 0.0 and math.isfinite(width)):
        raise ValueError(f"a loop form's logistic blend width must be positive, got {width!r}")
    return 1.0 / float(width)


def _run_fast(force: _FastForce | _MeasuredFast, inp: LoopInputs) -> LoopResult:
    """The loop of :func:`_run_loop` with the force in its loop form, stepped by the compiled
    kernel (:func:`model.loop_kernel.run_chunk`): the coefficients are formed here in numpy per
    chunk of samples, the time loop (the scheme, stop and instability rules of the generic path;
    the acceleration from a quadratic for one block, Newton for a blend) runs compiled."""
    from model.loop_kernel import run_chunk

    P, R, n = force.P, inp.n_runs, inp.n_max
    m = inp.mass_kg
    cd, cr = inp.drag_coef, inp.rolling_coef
    normal_static = m * G0 * math.cos(inp.grade_rad)
    lag = force.lag
    blend = force.blend is not None
    inv_width = 0.0
    if blend:
        inv_width = _logistic_width(force.form)
        if inv_width is None:
            raise ValueError("the closed loop's compiled kernel blends two blocks by a logistic "
                             "weight 1 / (1 + exp(a / width)); this model's loop form has another")
    fz0_lt, fz1_lt = force.fz_terms()

    steps = np.arange(n)[:, None] < inp.n_samples[None, :]
    HV = np.where(steps, 0.5 * inp.dt_s[None, :], 0.0)       # (n, R) half steps
    HV[0] = 0.0
    HV2 = HV * HV
    Q = np.array(inp.tyre_fx_N.T - inp.grade_force_N, order="C")   # drive less the grade
    NK1 = np.zeros((P, R))
    if not cr:
        NK0 = np.zeros((n, R))
    elif fz1_lt is not None:
        NK0 = np.array(np.broadcast_to(normal_static + fz0_lt[None, :], (n, R)), order="C")
        NK1 = np.array(np.broadcast_to(fz1_lt, (P, R)), dtype=np.float64, order="C")
    else:
        NK0 = np.array(normal_static + inp.hitch_fz_N.T, order="C")
    if lag is None:
        lag_on = False
        lagA, lagB, lagC = np.zeros((1, 1, 0, 0)), np.zeros((1, 1, 0)), np.zeros((1, 1, 0))
        lagD = np.ones((1, 1))
        order = 0
    else:
        lag_on = True
        lagA, lagB, lagC, lagD = (np.array(z, dtype=np.float64, order="C")
                                  for z in (lag.A, lag.B, lag.C, lag.D))
        order = lag.order

    out_v = np.empty((P, R, n))
    out_x = np.empty((P, R, n))
    out_a = np.empty((P, R, n))
    out_f = np.empty((P, R, n))
    # writable C arrays throughout: one compiled specialisation of the kernel
    v = np.array(np.broadcast_to(inp.signals["speed"][:, 0], (P, R)), dtype=np.float64,
                 order="C")
    x, a, f, u = (np.zeros((P, R)) for _ in range(4))
    active = np.ones((P, R), dtype=np.bool_)
    stopped = np.zeros((P, R), dtype=np.bool_)
    reason = np.zeros((P, R), dtype=np.int8)
    unstable_at = np.full((P, R), np.nan)
    first_bad = np.full((P, R), n, dtype=np.int64)
    s_lag = np.zeros((P, R, order))
    u0, rest, max_res = (np.zeros((P, R)) for _ in range(3))
    braked = np.array(inp.braked, dtype=np.bool_, order="C")
    time_s = np.array(inp.time_s, dtype=np.float64, order="C")
    # samples per chunk: the coefficient arrays stay within a few megabytes
    chunk = int(min(n, max(_CHUNK, _CHUNK_BYTES // (8 * 4 * force.n_blocks * R * P))))
    for k0 in range(0, n, chunk):
        k1 = min(n, k0 + chunk)
        coef = force.coefficient_array(k0, k1)
        run_chunk(k0, k1, coef, HV, HV2, Q, braked, time_s, NK0, NK1,
                  m, cd, cr, _RESIDUAL_TOLERANCE * m, 1e-8 * m, 1e-3 * m,
                  _ACCEL_LIMIT, _SPEED_LIMIT, blend, inv_width, _NEWTON_MAX, _BISECTIONS,
                  lag_on, lagA, lagB, lagC, lagD,
                  v, x, a, f, u, active, stopped, reason, unstable_at, first_bad,
                  s_lag, u0, rest, max_res, out_v, out_x, out_a, out_f)
    return LoopResult(out_v, out_x, out_a, out_f, reason == 0, reason, unstable_at, max_res, inp)


class _MeasuredFast:
    """The run's recorded F_xh as a loop form of one constant block (one particle)."""

    blend = None
    lag = None

    def __init__(self, inp: LoopInputs) -> None:
        self.inp, self.P = inp, 1
        self.fxh = inp.signals["hitch_fx"]

    def fz_terms(self):
        return None, None

    n_blocks = 1

    def coefficients(self, k0: int, k1: int):
        c0 = self.fxh[:, k0:k1].T[:, None, :].copy()
        zero = np.zeros_like(c0)
        return [(c0, zero, zero, zero)]

    def coefficient_array(self, k0: int, k1: int) -> np.ndarray:
        out = np.zeros((1, self.inp.n_runs, 4, k1 - k0, 1))
        out[0, :, 0, :, 0] = self.fxh[:, k0:k1]
        return out


METHODS = ("fast", "generic")
"""How :func:`simulate_loop` evaluates the model: its loop form (``fast``) or its design columns
at every step (``generic``, the reference the fast path is tested against)."""


def simulate_loop(inputs: LoopInputs, model: HitchModel, theta: np.ndarray, *,
                  method: str = "fast") -> LoopResult:
    """Run the closed loop of every particle of ``theta`` ``(P, n_params)`` over every run.

    Parameters
    ----------
    inputs
        From :func:`prepare_loop` with the same ``model``.
    model
        The hitch model (read through its class interface: its loop form or design columns,
        parameter layout, F_zh source and output dynamics).
    theta
        Coefficients in the order of ``model.param_names``.
    method
        ``"fast"`` (default): the model's loop form, its columns evaluated once before the time
        loop, which runs compiled (:mod:`model.loop_kernel`); a model whose columns turn out not
        to be affine in the states, or whose blend weight is not a logistic, falls back to the
        generic path. ``"generic"``: the design columns evaluated at every step (static models
        only), the reference.

    Returns
    -------
    LoopResult
        ``(P, R, n)`` trajectories and the per-particle, per-run stability flags.
    """
    if method not in METHODS:
        raise ValueError(f"closed-loop method must be one of {', '.join(METHODS)}, not {method!r}")
    _check_model(model)
    if (inputs.hitch_fz_N is None) != model.uses_load_transfer:
        raise ValueError("the loop inputs were prepared for another F_zh source than the model's")
    theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    if theta.ndim != 2 or theta.shape[1] != model.n_params:
        raise ValueError(f"model {model.name!r} has {model.n_params} parameters "
                         f"{list(model.param_names)}, got theta of shape {theta.shape}")
    if inputs.mode == "brake-pressure":
        from model.reference_tractor import run_brake_pressure
        return run_brake_pressure(model, theta, inputs)
    form = model.loop_form()
    missing = [r for r in model._column_roles() if r not in _STATE_ROLES and r not in inputs.signals]
    if missing:
        raise ValueError(f"the loop inputs were prepared for another model: model {model.name!r} "
                         f"reads {', '.join(missing)}, which they do not carry (prepare_loop(runs, "
                         "model))")
    if method == "fast":
        tables = _tables_for(model, form, inputs)
        logistic = form.weight is None or _logistic_width(form) is not None
        if tables.affine and logistic:
            return _run_fast(_FastForce(model, form, tables, theta, inputs), inputs)
        if not logistic and model.n_dynamic:
            raise ValueError(
                f"hitch model {model.name!r}: its loop form blends two blocks by a weight that is "
                "not the logistic 1 / (1 + exp(a / width)) the compiled loop evaluates, and the "
                "generic per-step loop runs static models only")
    _check_generic(model)
    return _run_loop(_ModelForce(model, theta, inputs), inputs)


def replay_measured(runs: Sequence[Run] | LoopInputs, *, method: str = "fast",
                    **options) -> LoopResult:
    """The loop driven by the runs' *measured* F_xh in place of a model (one particle).

    With the recorded tyre forces (or, in mode ``brake-pressure``, the tractor's own tyres and
    brakes) and the recorded coupling force the loop should reproduce the recorded speed and
    displacement: the consistency check of the simulator itself. ``options`` as
    :func:`prepare_loop`; ``method`` as :func:`simulate_loop`.
    """
    if method not in METHODS:
        raise ValueError(f"closed-loop method must be one of {', '.join(METHODS)}, not {method!r}")
    inp = runs if isinstance(runs, LoopInputs) else prepare_loop(runs, None, **options)
    if "hitch_fx" not in inp.signals:
        raise ValueError("the loop inputs carry no measured hitch_fx")
    if inp.mode == "brake-pressure":
        from model.reference_tractor import run_brake_pressure
        return run_brake_pressure(None, None, inp)
    if method == "fast":
        return _run_fast(_MeasuredFast(inp), inp)
    return _run_loop(_MeasuredForce(inp), inp)


def load_kernel() -> None:
    """Load the compiled time loop now (from numba's cache, or compiling it on a first run), so
    that a process that will loop (a fit worker) does not pay for it in its first fit: one loop
    of one particle over a run of a few samples held in memory (the kernel is compiled once for
    every loop kind, so any loop loads it)."""
    from model.hitch import get_model
    from model.run import run_from_arrays

    n = 20
    run = run_from_arrays("load-kernel", np.arange(n) * 0.025, {
        "Vx": np.full(n, 60.0), "Ax": np.zeros(n), "Fx_H": np.full(n, -1e4),
        "Fz_H": np.full(n, 1.5e5), "Pbk_Con": np.zeros(n), "Fx_L1": np.zeros(n),
        "Fx_R1": np.zeros(n), "Fx_L2": np.zeros(n), "Fx_R2": np.zeros(n)}, payload_kg=10000.0)
    model = get_model("velocity")
    simulate_loop(prepare_loop([run], model), model, np.zeros((1, model.n_params)))
