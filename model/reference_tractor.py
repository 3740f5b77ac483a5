"""The reference simulator's tractor alone, driven by its brake signal, a hitch model on the coupling.

The closed loop's mode ``brake-pressure`` (:mod:`model.closed_loop`): where mode ``tyre-forces``
drives the tractor with its *recorded* tyre forces, this one computes them, so the stopping distance
responds to the loop. The tractor is :mod:`model.reference`'s, unchanged: body x, z and pitch on
its two axles' suspensions, four wheel spins with Magic Formula tyres through first-order carcass
deflections, brake chambers (per-axle transport delay and first-order lag, torque = gain x
pressure, a Coulomb friction torque solved implicitly), drag, grade, and the drive torque that held
the run-in speed, released at the treadle application. The semitrailer is replaced by the hitch
model: the coupling point carries ``-F_xh`` and ``-F_zh``, ``F_xh`` the model's at the tractor's
speed, displacement and acceleration (the acceleration solved with it, as the model's ``-A22 a``
and a load-transfer F_zh make it implicit), ``F_zh`` the run's channel or the load transfer.

Inputs from the run: the brake signal (``Pbk_Con``, taken linear between samples, as the treadle's
ramp is), the initial speed, the model's open-loop roles and F_zh. The initial state is the
tractor's steady state at that speed under the coupling force of the first sample (which fixes the
axle loads, the tyres' carcass stiffness and the run-in drive torque, as in the reference).

Integration: the reference's scheme and step (semi-implicit Euler at most ``max_step_s``, an
integer fraction of the run's sample interval; carcass deflections and chamber pressures exact
over a step); the model's coefficients and the run's signals are linear between samples, a lag
of the model runs at the step. Runs of one sample interval are integrated together.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from model.reference import (
    _inverse_magic_formula,
    tractor_axle_forces,
    tyre_deflection,
    tyre_forces,
)
from model.reference_params import DEFAULT_PARAMS, ReferenceParams
from model.units import G0
from model.vehicle import VehicleParams

if TYPE_CHECKING:  # the loop imports this module lazily; no import cycle at run time
    from model.closed_loop import LoopInputs, LoopResult
    from model.hitch.base import HitchModel

__all__ = ["TractorSetup", "run_brake_pressure", "tractor_setup"]

_WHEEL_AXLE = np.array([0, 0, 1, 1])  # steer L/R, drive L/R
_NO_MASS = 1e-3


class TractorSetup:
    """What mode ``brake-pressure`` reads besides :class:`model.closed_loop.LoopInputs`.

    Attributes
    ----------
    params, vehicle
        The reference simulator's parameters and the tractor's (thesis Table 1 by default).
    brake_MPa
        ``(R, n)`` the treadle signal.
    apply_s
        ``(R,)`` when the treadle leaves zero (the drive torque is released from then).
    """

    def __init__(self, params: ReferenceParams, vehicle: VehicleParams, brake_MPa: np.ndarray,
                 apply_s: np.ndarray) -> None:
        self.params, self.vehicle = params, vehicle
        self.brake_MPa, self.apply_s = brake_MPa, apply_s


def tractor_setup(runs, vehicle: VehicleParams, params: ReferenceParams | None,
                  n: int) -> TractorSetup:
    """Read the brake signals of ``runs`` (padded to ``n`` samples) for the tractor."""
    from model.closed_loop import _pad

    for run in runs:
        run.require("brake")
    brake = _pad([r.brake_MPa for r in runs], n)
    apply = []
    for r in runs:
        # (a threshold, not > 0: a sample time a rounding past the treadle's start must not
        # count as applied)
        on = np.flatnonzero(r.brake_MPa > 1e-6 * max(float(np.max(r.brake_MPa)), 1e-300))
        k = int(on[0]) if on.size else r.n_samples - 1
        apply.append(float(r.time_s[max(k - 1, 0)] - r.time_s[0]))
    return TractorSetup(params or DEFAULT_PARAMS, vehicle, brake, np.array(apply))


def run_brake_pressure(model: HitchModel | None, theta: np.ndarray | None,
                       inp: LoopInputs) -> LoopResult:
    """The loop of mode ``brake-pressure`` for every particle of ``theta`` (or, with ``model``
    ``None``, the runs' measured F_xh) over every run: :class:`model.closed_loop.LoopResult`."""
    from model.closed_loop import (
        LoopResult,
        _FastForce,
        _MeasuredFast,
        _tables_for,
    )

    if model is None:
        force = _MeasuredFast(inp)
    else:
        form = model.loop_form()
        tables = _tables_for(model, form, inp)
        if not tables.affine:
            raise ValueError(f"hitch model {model.name!r}: mode brake-pressure needs design "
                             "columns affine in the tractor's states (its loop form)")
        setup = inp.tractor
        substeps = np.maximum(1, np.ceil(inp.dt_s / setup.params.max_step_s - 1e-9)).astype(int)
        force = _FastForce(model, form, tables, theta, inp, dt_lag_s=inp.dt_s / substeps)
    P, R, n = force.P, inp.n_runs, inp.n_max
    out = {k: np.zeros((P, R, n)) for k in ("v", "x", "a", "f")}
    reason = np.zeros((P, R), dtype=np.int8)
    unstable_at = np.full((P, R), np.nan)
    max_res = np.zeros((P, R))
    for dt in np.unique(inp.dt_s):
        runs = np.flatnonzero(inp.dt_s == dt)
        _integrate_group(force, inp, runs, float(dt), out, reason, unstable_at)
    return LoopResult(out["v"], out["x"], out["a"], out["f"], reason == 0, reason, unstable_at,
                      max_res, inp)


def _integrate_group(force, inp, runs: np.ndarray, interval_s: float, out, reason,
                     unstable_at) -> None:
    setup: TractorSetup = inp.tractor
    p, v = setup.params, setup.vehicle
    P = force.P
    Rg = runs.size
    B = P * Rg
    n_run = inp.n_samples[runs]
    n = int(n_run.max())
    substeps = max(1, math.ceil(interval_s / p.max_step_s - 1e-9))
    dt = interval_s / substeps
    g = G0
    grade = inp.grade_rad
    cgr, sgr = math.cos(grade), math.sin(grade)
    m = v.m1_kg
    inertia = v.I1_kgm2
    r = v.wheel_radius_m
    iw = v.wheel_inertia_kgm2
    a_ax = np.array([v.C1_m, -v.B1_m])
    h_ax = np.array([r - v.H_m, r - v.H_m])
    a_h1, h_h1 = -(v.B1_m - v.D1_m), v.H1_m - v.H_m
    k_s = np.array(p.suspension_stiffness_Npm[:2])
    c_s = np.array(p.suspension_damping_Nspm[:2])
    Bt, Ct, Et, mu = p.tyre_B, p.tyre_C, p.tyre_E, p.tyre_mu
    v_min, v_low = p.tyre_min_speed_mps, p.tyre_low_speed_mps
    gains = np.array(p.brake_gain_NmpMPa[:2])
    delays = np.array(p.brake_delay_s[:2])
    lag_keep = np.exp(-dt / np.array(p.brake_lag_s[:2]))
    cd = 0.5 * p.air_density_kgpm3 * v.Cd * v.A1_m2
    cr = v.Cr

    def per_run(x):
        """``(Rg,)`` or ``(Rg, k)`` -> ``(B,)``/``(B, k)``: the batch is particles x runs."""
        return np.broadcast_to(x[None], (P, *x.shape)).reshape(B, *x.shape[1:])

    def batch(x):
        """``(P, Rg)`` -> ``(B,)``."""
        return np.broadcast_to(x, (P, Rg)).reshape(B)

    time = inp.time_s[runs] - inp.time_s[runs, :1]                  # (Rg, n_max)
    brake = setup.brake_MPa[runs]
    fzm = inp.hitch_fz_N[runs] if inp.hitch_fz_N is not None else None
    fz0_lt, fz1_lt = force.fz_terms()
    if fz1_lt is not None:
        fz_static = per_run(fz0_lt[runs])
        fz_gain = fz1_lt[:, runs].reshape(B)

    # the model's coefficients, all samples of the group (sub-chunks would bound memory at 1 kHz;
    # a group's coefficients are (blocks x 4) arrays of n x P x Rg)
    blocks = [[c[:, :, runs].reshape(c.shape[0], B) for c in blk]
              for blk in force.coefficients(0, inp.n_max)]
    blend = force.blend
    lag = force.lag
    if lag is not None:
        lagA = lag.A[:, runs].reshape(B, lag.order, lag.order)
        lagB = lag.B[:, runs].reshape(B, lag.order)
        lagC = lag.C[:, runs].reshape(B, lag.order)
        lagD = lag.D[:, runs].reshape(B)
        lag_state = np.zeros((B, lag.order))

    # past a run's end its inputs repeat the last sample: the padded arrays need no clipping
    slopes = [[np.diff(c, axis=0, append=c[-1:]) for c in blk] for blk in blocks]

    def coeffs_at(k, frac):
        """Per block ``(c0, cv, cx, ca)`` at sample ``k`` + ``frac``, linear between samples."""
        if frac == 0.0:
            return [[c[k] for c in blk] for blk in blocks]
        return [[c[k] + frac * d[k] for c, d in zip(blk, dblk, strict=True)]
                for blk, dblk in zip(blocks, slopes, strict=True)]

    def signal_at(arr, k, frac):
        k1 = min(k + 1, arr.shape[1] - 1)
        return per_run(arr[:, k] + frac * (arr[:, k1] - arr[:, k]))

    # ---- initial steady state under the first sample's coupling force
    u0 = per_run(inp.signals["speed"][runs, 0])
    c_first = coeffs_at(0, 0.0)

    def static_force(cs, U, X, A):
        parts = [c0 + cv * U + cx * X + ca * A for (c0, cv, cx, ca) in cs]
        if blend is None:
            return parts[0]
        w = float(blend(np.zeros(1))[0][0]) if np.isscalar(A) else blend(A)[0]
        return parts[1] + w * (parts[0] - parts[1])

    fxh0 = static_force(c_first, u0, 0.0, 0.0)
    fzh0 = fzm[:, 0] if fzm is not None else None
    fzh0 = per_run(fzh0) if fzh0 is not None else fz_static
    drag0 = cd * u0 * u0
    sx = fxh0 + drag0 + m * g * sgr
    sz = fzh0 + m * g * cgr
    fz1, fz2, fx1, fx2 = tractor_axle_forces(v, sx, sz, fxh0, fzh0, cr)
    drive_torque = r * (0.5 * fx2 + cr * 0.5 * fz2)
    fz0 = np.column_stack([fz1, fz2])
    fx0_wheel = 0.5 * np.column_stack([fx1, fx1, fx2, fx2])
    fzw0 = 0.5 * fz0[:, _WHEEL_AXLE]
    c_ty = Bt * Ct * mu * fzw0 / p.tyre_relaxation_m
    d_ty0 = p.tyre_low_speed_damping_sm * fzw0
    kappa0 = _inverse_magic_formula(fx0_wheel, mu * fzw0, Bt, Ct, Et)
    omega = (u0[:, None] + kappa0 * np.maximum(np.abs(u0[:, None]), v_min)) / r
    e = fx0_wheel / c_ty
    pch = np.zeros((B, 2))
    Z0 = v.H_m
    X = np.zeros(B)            # displacement of the CG since the first sample
    Z = np.full(B, Z0)
    TH = np.zeros(B)
    U = u0.copy()
    W = np.zeros(B)
    Qr = np.zeros(B)
    apply_s = per_run(setup.apply_s[runs])
    first_bad = np.full(B, n)
    why = np.zeros(B, dtype=np.int8)
    ov, ox, oa, of = (np.zeros((n, B)) for _ in range(4))
    u_first = None

    n_steps = (n - 1) * substeps
    # the treadle at each chamber, delayed, at mid-step (linear between the run's samples)
    t_mid = np.arange(n_steps + 1) * dt + 0.5 * dt
    chamber_cmd = np.empty((n_steps + 1, Rg, 2))
    for i in range(Rg):
        for j in range(2):
            chamber_cmd[:, i, j] = np.interp(t_mid - delays[j], time[i, : n_run[i]],
                                             brake[i, : n_run[i]])
    ax_prev = np.zeros(B)
    with np.errstate(all="ignore"):
        for step in range(n_steps + 1):
            k, sub = divmod(step, substeps)
            frac = sub / substeps
            t = (k + frac) * interval_s
            # ---- kinematics
            cth, sth = np.cos(TH)[:, None], np.sin(TH)[:, None]
            rx = a_ax * cth + h_ax * sth
            dz = (Z[:, None] - Z0) - a_ax * sth + h_ax * (cth - 1.0)
            dzdot = W[:, None] - rx * Qr[:, None]
            fz = np.maximum(fz0 - k_s * dz - c_s * dzdot, 0.0)
            u_ax = U[:, None] + (h_ax * cth - a_ax * sth) * Qr[:, None]
            c1, s1 = cth[:, 0], sth[:, 0]
            r1x, r1z = a_h1 * c1 + h_h1 * s1, -a_h1 * s1 + h_h1 * c1
            # ---- tyres
            fzw = 0.5 * fz[:, _WHEEL_AXLE]
            uw = u_ax[:, _WHEEL_AXLE]
            ftyre, edot, d_ty, k_v, denom = tyre_forces(omega * r - uw, uw, fzw, e, mu, Bt, Ct,
                                                         Et, v_min, d_ty0, v_low, c_ty)
            tbw = (gains * pch)[:, _WHEEL_AXLE]
            cap = tbw + r * cr * 0.5 * fz[:, _WHEEL_AXLE]
            fx_ax = ftyre[:, 0::2] + ftyre[:, 1::2]
            # ---- the coupling: F_xh and the acceleration together
            drive = fx_ax[:, 0] + fx_ax[:, 1] - cd * U * np.abs(U) - m * g * sgr
            cs = coeffs_at(k, frac)
            if lag is None or step == 0:
                Dl, El = 1.0, 0.0
            else:
                Dl = lagD
                El = (1.0 - lagD) * u_first + np.einsum("bi,bi->b", lagC, lag_state)
            parts = [(c0 + cv * U + cx * X, ca) for (c0, cv, cx, ca) in cs]
            if blend is None:
                U0, S = parts[0]
                mass = m + Dl * S
                ax = (drive - Dl * U0 - El) / mass
                u_static = U0 + S * ax
            else:
                (Ub, Sb), (Ut, St) = parts
                ax, u_static, unsolved = _solve_blend(blend, m, drive, Dl, El, Ub, Sb, Ut, St,
                                                      ax_prev)
                mass = np.where(unsolved, 0.0, m)
            fhx = Dl * u_static + El
            ax_prev = ax
            if step == 0:
                u_first = u_static.copy()
            fhz = fz_static + fz_gain * ax if fz1_lt is not None else signal_at(fzm, k, frac)
            # ---- body
            # moments about the CG, nose down positive; ground contact at z = 0
            mom = -Z[:, None] * fx_ax - rx * fz
            fz_t = fz[:, 0] + fz[:, 1] - fhz - m * g * cgr
            my_t = mom[:, 0] + mom[:, 1] - (r1z * fhx - r1x * fhz)
            az = fz_t / m
            aq = my_t / inertia
            # ---- instability: diverged or the coupling took the tractor's inertia
            newly = (first_bad == n) & ~((np.abs(U) <= 150.0) & (np.abs(ax) <= 100.0)
                                         & np.isfinite(X) & (mass > _NO_MASS * m))
            if newly.any():
                no_mass = newly & ~(mass > _NO_MASS * m) & np.isfinite(ax)
                why[newly] = np.where(no_mass[newly], 2, 1)
                first_bad[newly] = k
            if sub == 0:
                ov[k], ox[k], oa[k], of[k] = U, X, ax, fhx
            if step == n_steps:
                break
            # ---- wheels: implicit in the carcass damping, Coulomb brake solved exactly
            release = np.clip(1.0 - (t - apply_s) / p.drive_release_s, 0.0, 1.0)
            jac = r * d_ty * k_v / denom
            m_eff = iw / dt + r * jac
            torque = -r * ftyre
            torque[:, 2:4] += (drive_torque * release)[:, None]
            w_free = omega + torque / m_eff
            thr = cap / m_eff
            omega = np.where(np.abs(w_free) <= thr, 0.0, w_free - np.sign(w_free) * thr)
            # ---- body: semi-implicit Euler
            U_old = U
            U = U + dt * ax
            W = W + dt * az
            Qr = Qr + dt * aq
            # the displacement as a run defines it, the trapezoid of the speed (the body's own
            # position, semi-implicit, runs half a step of speed ahead)
            X = X + 0.5 * dt * (U_old + U)
            Z = Z + dt * W
            TH = TH + dt * Qr
            # ---- carcass deflection, exact for coefficients frozen over the step
            cth, sth = np.cos(TH)[:, None], np.sin(TH)[:, None]
            u_new = (U[:, None] + (h_ax * cth - a_ax * sth) * Qr[:, None])[:, _WHEEL_AXLE]
            slip_new = omega * r - u_new
            e = tyre_deflection(e, slip_new, k_v, denom, c_ty, dt, mu * fzw)
            # ---- chamber pressures: the delayed treadle through a first-order lag
            cmd = per_run(chamber_cmd[step])
            pch = cmd + (pch - cmd) * lag_keep
            if lag is not None:
                wk = (u_static - u_first)[:, None]
                lag_state = np.einsum("bij,bj->bi", lagA, lag_state) + lagB * wk
    # frozen from the first unstable sample at the last good one
    for name, arr in (("v", ov), ("x", ox), ("a", oa), ("f", of)):
        ks = np.arange(n)[:, None]
        last = np.clip(first_bad - 1, 0, None)
        good = arr[last, np.arange(B)]
        arr = np.where(ks >= first_bad[None, :], good[None, :], arr)
        full = np.empty((arr.shape[1], inp.n_max))
        full[:, :n] = arr.T
        full[:, n:] = arr[-1][:, None]
        out[name][:, runs] = full.reshape(P, Rg, inp.n_max)
    bad = first_bad < n
    code = why.reshape(P, Rg)
    reason[:, runs] = np.where(bad.reshape(P, Rg), code, 0)
    at = np.where(bad, inp.time_s[np.tile(runs, P), np.minimum(first_bad, inp.n_max - 1)], np.nan)
    unstable_at[:, runs] = at.reshape(P, Rg)


def _solve_blend(blend, m, drive, D, E, Ub, Sb, Ut, St, a0):
    """``m a = drive - D u(a) - E`` with ``u`` the blend of two affine forces, elementwise:
    Newton from ``a0`` to a residual of 1e-9 m, bisection over +-100 m/s^2 where Newton fails (a
    steep blend can fold the balance). Returns ``a``, ``u(a)`` and where no root was found."""
    def parts(a):
        w, dw = blend(a)
        g = (Ub - Ut) + (Sb - St) * a
        u = Ut + St * a + w * g
        r = m * a - drive + D * u + E
        dr = m + D * (St + w * (Sb - St) + dw * g)
        return r, dr, u

    a = a0.copy()
    done = np.zeros(a.shape, dtype=bool)
    for _ in range(12):
        r, dr, u = parts(a)
        done |= np.abs(r) <= 1e-9 * m
        move = ~done & (dr > _NO_MASS * m)
        if not move.any():
            break
        a = np.where(move, a - r / np.where(move, dr, 1.0), a)
    else:
        r, dr, u = parts(a)
    failed = ~(np.abs(r) <= 1e-6 * m)
    unsolved = np.zeros(a.shape, dtype=bool)
    if failed.any():
        i = np.flatnonzero(failed)
        sub = [np.broadcast_to(x, a.shape)[i] for x in (drive, D, E, Ub, Sb, Ut, St)]

        def rsub(aa):
            w, _ = blend(aa)
            u_ = sub[5] + sub[6] * aa + w * ((sub[3] - sub[5]) + (sub[4] - sub[6]) * aa)
            return m * aa - sub[0] + sub[1] * u_ + sub[2], u_

        lo, hi = np.full(i.size, -100.0), np.full(i.size, 100.0)
        bracketed = (rsub(lo)[0] < 0) & (rsub(hi)[0] > 0)
        for _ in range(48):
            mid = 0.5 * (lo + hi)
            neg = rsub(mid)[0] < 0
            lo, hi = np.where(neg, mid, lo), np.where(neg, hi, mid)
        a_b = 0.5 * (lo + hi)
        _, u_b = rsub(a_b)
        a[i] = np.where(bracketed, a_b, a[i])
        u[i] = np.where(bracketed, u_b, u[i])
        unsolved[i] = ~bracketed
    return a, u, unsolved
