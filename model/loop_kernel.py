"""Compiled time loop of the closed loop's fast path (mode ``tyre-forces``).

:mod:`model.closed_loop` forms the loop's coefficients in numpy (the model's columns at unit
states, once per load case, contracted with the swarm's coefficients per chunk of samples); this
module steps the loop through those samples. The loop is sequential in time and every
``(particle, run)`` element is independent of the others, so the kernel is a scalar loop over
particles, runs and samples, compiled by numba: numpy would pay its per-operation overhead on
every sample (about 30 us per step whatever the swarm), the compiled loop pays a few nanoseconds
per element and step.

Per step and element it does what ``docs/closed-loop.md`` describes: the trapezoid's speed and
displacement affine in the new acceleration, one block's balance as a quadratic in it (the drag),
solved in closed form; a logistic blend of two blocks by Newton from the previous sample's
acceleration, bisection over the plausible accelerations where Newton cannot follow a folded
balance; the lag's two-state recursion; stop and hold at the interpolated zero crossing;
instability flags (diverged, no mass, no convergence) with the element frozen at its last good
state; the largest force-balance residual of the samples solved.

Caching: compiled code is cached on disk (``cache=True``) so a new process loads it instead of
compiling. numba writes its cache next to this file when it can; in a container the package is
usually read-only, so when ``NUMBA_CACHE_DIR`` is not set and this directory cannot be written
to, the cache goes to the user's cache directory or, failing that, the temporary directory; if
none is writable (or ``NUMBA_CACHE_DIR`` names a directory that is not) the kernel is compiled
per process without a cache. The kernel releases the GIL
(``nogil``), so threads of one worker run loops in parallel; each process compiles or loads it
once, on the first call.
"""

from __future__ import annotations

import contextlib
import math
import os
import tempfile
from pathlib import Path

__all__ = ["CACHE_DIR", "CACHING", "run_chunk"]


def _writable(path: Path) -> bool:
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path, prefix=".hitchfit-probe-"):
            return True
    except OSError:
        return False


def _cache_dir() -> Path | None:
    """Where numba's cache goes: ``None`` for numba's own choice (next to this file, or
    ``NUMBA_CACHE_DIR`` when set), else a writable directory; raises ``LookupError`` if none
    (or if ``NUMBA_CACHE_DIR`` is set to one that cannot be written to: the user chose it, so it
    is not replaced, and numba would refuse to cache)."""
    given = os.environ.get("NUMBA_CACHE_DIR")
    if given:
        if _writable(Path(given)):
            return None
        raise LookupError(f"NUMBA_CACHE_DIR {given} cannot be written to")
    here = Path(__file__).resolve().parent
    if _writable(here / "__pycache__"):
        return None
    candidates = []
    xdg = os.environ.get("XDG_CACHE_HOME")
    if xdg:
        candidates.append(Path(xdg) / "hitchfit" / "numba")
    with contextlib.suppress(RuntimeError, KeyError):   # no home directory (a container's --user)
        candidates.append(Path.home() / ".cache" / "hitchfit" / "numba")
    uid = os.getuid() if hasattr(os, "getuid") else "user"
    candidates.append(Path(tempfile.gettempdir()) / f"hitchfit-numba-{uid}")
    for c in candidates:
        if _writable(c):
            return c
    raise LookupError("no writable directory for numba's cache")


try:
    _dir = _cache_dir()
    CACHING = True
except LookupError:
    _dir = None
    CACHING = False
if _dir is not None:
    # before numba is imported: its configuration reads the environment then
    os.environ["NUMBA_CACHE_DIR"] = str(_dir)

import numba  # noqa: E402
import numpy as np  # noqa: E402

if _dir is not None:
    numba.config.CACHE_DIR = str(_dir)   # in case numba was imported before this module
CACHE_DIR: str | None = (str(_dir) if _dir is not None else
                         (os.environ.get("NUMBA_CACHE_DIR") or None) if CACHING else None)
"""The directory numba caches the kernel in when it is not next to this file (``None`` then, or
when caching is off: :data:`CACHING`)."""

_jit = numba.njit(cache=CACHING, nogil=True, error_model="numpy")


@_jit
def _blend_parts(a, V0, hv, MS, K0, dU0, dS, D, cd, cr, nk0, nk1, inv_width):
    """The blend's balance ``r(a)``, ``dr/da`` and the weight ``w`` and set difference ``g``
    (the static force is ``U0t + St a + w g``)."""
    w = 1.0 / (1.0 + math.exp(a * inv_width))
    dw = (w * w - w) * inv_width
    g = dU0 + dS * a
    vv = V0 + hv * a
    av = abs(vv)
    r = MS * a + K0 + D * (w * g) + (cd * vv) * av
    dr = MS + D * (w * dS + dw * g) + av * (2.0 * cd * hv)
    if cr != 0.0:
        sv = np.sign(vv)
        r = r + cr * (nk0 + nk1 * a) * sv
        dr = dr + cr * nk1 * sv
    return r, dr, w, g


@_jit
def _affine_root(sigma, V0, hv, hv2, M1, C0, cd, cr, nk0, nk1):
    """The quadratic's root on the drag's branch ``sigma``, continuous with the drag-free one,
    written without cancellation; and its ``A1``, ``A2``."""
    sV = (sigma * cd) * V0
    A2 = (sigma * cd) * hv2
    A1 = M1 + (2.0 * hv) * sV
    A0 = C0 + sV * V0
    if cr != 0.0:
        A1 = A1 + sigma * cr * nk1
        A0 = A0 + sigma * cr * nk0
    return -2.0 * A0 / (A1 + np.sqrt(A1 * A1 - 4.0 * A2 * A0)), A1, A2


@_jit
def run_chunk(k0, k1, coef, HV, HV2, Q, braked, time_s, NK0, NK1,
              m, cd, cr, tol, tight, min_dr, accel_limit, speed_limit,
              blend, inv_width, newton_max, bisections,
              lag, lagA, lagB, lagC, lagD,
              v_s, x_s, a_s, f_s, u_s, active, stopped, reason, unstable_at, first_bad,
              s_lag, u0_s, rest_s, max_res,
              out_v, out_x, out_a, out_f):
    """Step every ``(particle, run)`` through samples ``k0..k1-1``, state carried in place.

    Parameters
    ----------
    k0, k1
        The samples of this chunk.
    coef
        ``(blocks, R, 4, k1 - k0, P)``: per block ``c0, cv, cx, ca``, the static force
        ``c0 + cv v + cx x + ca a`` at each sample (F_zh folded in).
    HV, HV2, Q
        ``(n, R)`` half step (0 at the first sample and past a run's end), its square, and the
        tyre force less the grade force.
    braked, time_s
        ``(R, n)`` the brake holds the tractor at rest; sample times.
    NK0, NK1
        Rolling resistance's normal load ``NK0[k, r] + NK1[p, r] a`` (read only if ``cr != 0``).
    m, cd, cr
        Tractor mass, drag coefficient ``0.5 rho Cd A1``, rolling coefficient (0: off).
    tol, tight, min_dr
        Residual flagged as no convergence, Newton's target residual, smallest ``dr/da``.
    accel_limit, speed_limit
        Divergence limits, and the bisection's bracket.
    blend, inv_width
        Two blocks blended by ``w(a) = 1 / (1 + exp(a inv_width))`` (else one block).
    newton_max, bisections
        Iteration counts.
    lag, lagA, lagB, lagC, lagD
        Output dynamics ``y = u0 + C s + D (u - u0)``, ``s <- A s + B (u - u0)``: ``(P, R, r, r)``,
        ``(P, R, r)``, ``(P, R, r)``, ``(P, R)`` (read only if ``lag``).
    v_s, x_s, a_s, f_s, u_s, active, stopped, reason, unstable_at, first_bad, s_lag, u0_s, rest_s
        ``(P, R)`` (``s_lag`` ``(P, R, r)``) state, updated in place: speed, displacement,
        acceleration, force, static force, not frozen, at rest, instability reason code and
        time and sample, lag state, the lag's rest force and its part ``(1 - D) u0``.
    max_res
        ``(P, R)`` largest force-balance residual of the samples solved, updated in place.
    out_v, out_x, out_a, out_f
        ``(P, R, n)`` trajectories, written at samples ``k0..k1-1``.
    """
    P = v_s.shape[0]
    R = v_s.shape[1]
    order = lagB.shape[2]
    s = np.empty(order)
    s_new = np.empty(order)
    w0 = 0.5  # the logistic's weight at a = 0: a blend at rest
    for p in range(P):
        for r in range(R):
            v = v_s[p, r]
            x = x_s[p, r]
            a = a_s[p, r]
            f = f_s[p, r]
            u = u_s[p, r]
            act = active[p, r]
            stp = stopped[p, r]
            u0 = u0_s[p, r]
            rest = rest_s[p, r]
            mres = max_res[p, r]
            nk1 = NK1[p, r]
            for i in range(order):
                s[i] = s_lag[p, r, i]
            for k in range(k0, k1):
                j = k - k0
                hv = HV[k, r]
                hv2 = HV2[k, r]
                q = Q[k, r]
                held = braked[r, k]
                nk0 = NK0[k, r] if cr != 0.0 else 0.0
                V0 = v + hv * a
                X0 = x + hv * (v + V0)
                c0a = coef[0, r, 0, j, p]
                cva = coef[0, r, 1, j, p]
                cxa = coef[0, r, 2, j, p]
                caa = coef[0, r, 3, j, p]
                U0a = c0a + cva * V0 + cxa * X0
                Sa = caa + hv * (cva + hv * cxa)
                if lag and k > 0:
                    D = lagD[p, r]
                    E = rest
                    for i in range(order):
                        E = E + lagC[p, r, i] * s[i]
                else:
                    D = 1.0    # at the first sample the lag rests on the static force
                    E = 0.0
                res = 0.0
                has_res = False
                bad = False
                if not blend:
                    M1 = m + D * Sa
                    C0 = D * U0a + E - q
                    # the drag's branch from the speed without it; corrected where that is wrong
                    sigma = math.copysign(1.0, V0 - hv * (C0 / M1))
                    a_new, A1, A2 = _affine_root(sigma, V0, hv, hv2, M1, C0, cd, cr, nk0, nk1)
                    v_new = V0 + hv * a_new
                    if sigma * v_new < 0.0:
                        a_new, A1, A2 = _affine_root(-sigma, V0, hv, hv2, M1, C0, cd, cr,
                                                     nk0, nk1)
                        v_new = V0 + hv * a_new
                    dr = A1 + 2.0 * A2 * a_new
                    bad = not (dr > min_dr)
                    u_new = U0a + Sa * a_new
                else:
                    c0b = coef[1, r, 0, j, p]
                    cvb = coef[1, r, 1, j, p]
                    cxb = coef[1, r, 2, j, p]
                    cab = coef[1, r, 3, j, p]
                    U0t = c0b + cvb * V0 + cxb * X0
                    St = cab + hv * (cvb + hv * cxb)
                    dU0 = U0a - U0t
                    dS = Sa - St
                    # a tractor held at rest stays there whatever the balance says: not solved
                    todo = act and not (stp and held)
                    MS = m + D * St
                    K0 = D * U0t + E - q
                    # Newton from the previous sample's acceleration (the continuation of the
                    # motion) to a residual far below the tolerance that flags a failure
                    an = a
                    rr, dr, w, g = _blend_parts(an, V0, hv, MS, K0, dU0, dS, D, cd, cr, nk0,
                                                nk1, inv_width)
                    for _it in range(newton_max):
                        if not (todo and abs(rr) > tight and dr > min_dr):
                            break
                        an = an - rr / dr
                        rr, dr, w, g = _blend_parts(an, V0, hv, MS, K0, dU0, dS, D, cd, cr,
                                                    nk0, nk1, inv_width)
                    u_new = U0t + St * an + w * g
                    res = abs(rr)
                    if not todo:
                        res = 0.0
                        dr = m
                    bad = (not (dr > min_dr)) and (not (res <= tight)) and todo
                    if todo and ((not (res <= tol)) or bad):
                        # a steep blend can fold the balance: bisection finds a root where
                        # Newton cannot follow one
                        lo = -accel_limit
                        hi = accel_limit
                        r_lo = _blend_parts(lo, V0, hv, MS, K0, dU0, dS, D, cd, cr, nk0, nk1,
                                            inv_width)[0]
                        r_hi = _blend_parts(hi, V0, hv, MS, K0, dU0, dS, D, cd, cr, nk0, nk1,
                                            inv_width)[0]
                        if r_lo < 0.0 and r_hi > 0.0:
                            for _b in range(bisections):
                                mid = 0.5 * (lo + hi)
                                if _blend_parts(mid, V0, hv, MS, K0, dU0, dS, D, cd, cr, nk0,
                                                nk1, inv_width)[0] < 0.0:
                                    lo = mid
                                else:
                                    hi = mid
                            an = 0.5 * (lo + hi)
                            _r, _d, w, g = _blend_parts(an, V0, hv, MS, K0, dU0, dS, D, cd, cr,
                                                        nk0, nk1, inv_width)
                            u_new = U0t + St * an + w * g
                            res = 0.0
                            bad = False
                    a_new = an
                    has_res = True
                    v_new = V0 + hv * a_new
                x_new = X0 + hv2 * a_new
                if k == 0:
                    if bad or not math.isfinite(a_new):
                        reason[p, r] = 2
                        unstable_at[p, r] = time_s[r, 0]
                        first_bad[p, r] = 0
                        act = False
                    if act:
                        a = a_new
                        u = u_new
                    f = u
                    if lag:
                        u0 = u
                        rest = (1.0 - lagD[p, r]) * u0
                    at_rest = False
                else:
                    # stop: speed crosses zero from above while the brakes hold the tractor
                    # (a stopped tractor has v = 0, so it cannot cross again while held)
                    crossing = v > 0.0 and v_new <= 0.0 and held
                    still = stp and held
                    if crossing:
                        x_new = x + hv * v * (v / (v - v_new))
                    if still:
                        x_new = x   # a tractor held at rest does not creep
                    stp = still or crossing
                    at_rest = stp
                    if stp:
                        # at rest the static force is the columns at zero speed and acceleration
                        # (a blend's weights at a = 0)
                        u_rest = c0a + cxa * x_new
                        if blend:
                            rest_b = coef[1, r, 0, j, p] + coef[1, r, 2, j, p] * x_new
                            u_rest = rest_b + w0 * (u_rest - rest_b)
                        a_new = 0.0
                        v_new = 0.0
                        u_new = u_rest
                        res = 0.0
                        bad = False
                    f_new = D * u_new + E if lag else u_new
                    diverged = not (abs(v_new) <= speed_limit and abs(a_new) <= accel_limit
                                    and math.isfinite(x_new))
                    failed = has_res and res > tol and not diverged and not bad
                    if act and (diverged or bad or failed):
                        if diverged:
                            reason[p, r] = 1
                        elif bad:
                            reason[p, r] = 2
                        else:
                            reason[p, r] = 3
                        unstable_at[p, r] = time_s[r, k]
                        first_bad[p, r] = k
                        act = False
                    if act:
                        v = v_new
                        x = x_new
                        a = a_new
                        f = f_new
                        u = u_new
                    # frozen particles keep their last good state: nothing grows or overflows
                if lag:
                    wk = u - u0
                    for i in range(order):
                        si = lagB[p, r, i] * wk
                        for jj in range(order):
                            si = si + lagA[p, r, i, jj] * s[jj]
                        s_new[i] = si
                    if act:
                        for i in range(order):
                            s[i] = s_new[i]
                if act and not at_rest:
                    # the force balance at the stored state (the tyre forces at rest are
                    # reactions: not a balance to check)
                    rb = m * a - q + cd * v * abs(v) + f
                    if cr != 0.0:
                        rb = rb + cr * (NK0[k, r] + nk1 * a) * np.sign(v)
                    if math.isfinite(rb) and abs(rb) > mres:
                        mres = abs(rb)
                out_v[p, r, k] = v
                out_x[p, r, k] = x
                out_a[p, r, k] = a
                out_f[p, r, k] = f
            v_s[p, r] = v
            x_s[p, r] = x
            a_s[p, r] = a
            f_s[p, r] = f
            u_s[p, r] = u
            active[p, r] = act
            stopped[p, r] = stp
            u0_s[p, r] = u0
            rest_s[p, r] = rest
            max_res[p, r] = mres
            for i in range(order):
                s_lag[p, r, i] = s[i]
