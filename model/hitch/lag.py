"""The mathematics of the second-order response lag ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``.

Closed-form step responses and first-order-hold step kernels for a whole swarm of ``(wn, zeta)``
at once, the FFT convolution that applies a kernel, and a plain sample-by-sample reference
(:func:`naive_lag`) for tests. :class:`model.hitch.lagged.LaggedModel` puts it behind a model.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import scipy.fft
import scipy.linalg

__all__ = [
    "FohRealization",
    "apply_response",
    "check_delay",
    "foh_realization",
    "lag_kernel_from_delay",
    "naive_lag",
    "second_order_foh_kernel",
    "second_order_modes",
    "second_order_step_response",
]


def _expm1_over_x(x: np.ndarray) -> np.ndarray:
    safe = np.where(x == 0.0, 1.0, x)
    return np.where(x == 0.0, 1.0, np.expm1(safe) / safe)


def _check_lag(wn_radps, zeta) -> tuple[np.ndarray, np.ndarray]:
    wn = np.asarray(wn_radps, dtype=np.float64).reshape(-1, 1)
    z = np.asarray(zeta, dtype=np.float64).reshape(-1, 1)
    if not (np.all(np.isfinite(wn)) and np.all(wn > 0)):
        raise ValueError(f"lag natural frequency wn must be finite and > 0 rad/s, got {wn.ravel()}")
    if not (np.all(np.isfinite(z)) and np.all(z >= 0)):
        raise ValueError(f"lag damping ratio zeta must be finite and >= 0, got {z.ravel()}")
    if wn.shape[0] != z.shape[0]:
        raise ValueError(f"wn and zeta must be the same length, got {wn.shape[0]} and {z.shape[0]}")
    return wn, z


def _second_order_modes(wn: np.ndarray, z: np.ndarray, t: np.ndarray):
    """The free response of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` as two functions of ``t``.

    ``c = e^{-zeta wn t} cos(wd t)``, ``s = e^{-zeta wn t} sin(wd t) / wd`` (underdamped) or with
    cosh/sinh and ``r = wn sqrt(zeta^2 - 1)`` (overdamped), ``s -> t e^{-wn t}`` at critical
    damping. Written so that nothing overflows or cancels badly: ``sin(wd t) / wd`` stays accurate
    as ``zeta -> 1``, the two decaying exponentials use the stable slow rate
    ``wn / (zeta + sqrt(zeta^2 - 1))`` and ``expm1`` where they nearly coincide. Both satisfy
    ``c' = -zeta wn c + wn^2 (zeta^2 - 1) s`` and ``s' = c - zeta wn s``.

    ``wn``, ``z`` are ``(P, 1)``, ``t`` ``(1, m)`` (or ``(P, m)``, per particle); returns two
    ``(P, m)`` arrays.
    """
    per_particle = t.shape[0] > 1
    c = np.empty((wn.shape[0], t.shape[1]))
    s = np.empty_like(c)
    q = (z - 1.0) * (z + 1.0)
    root = np.sqrt(np.abs(q))
    under = (q < 0).ravel()
    if under.any():
        w, zu = wn[under], z[under]
        t_u = t[under] if per_particle else t
        wd = w * root[under]
        decay = np.exp(-zu * w * t_u)
        angle = wd * t_u
        c[under] = decay * np.cos(angle)
        # sin(wd t) / wd, not zeta / sqrt(1 - zeta^2): no blow-up as zeta -> 1 (wd -> 0)
        s[under] = decay * np.where(wd > 0, np.sin(angle) / np.where(wd > 0, wd, 1.0), t_u)
    over = ~under
    if over.any():
        w, zo, ro = wn[over], z[over], root[over]
        t_o = t[over] if per_particle else t
        slow_rate = w / (zo + ro)          # = zeta wn - r, without the cancellation
        fast_rate = w * (zo + ro)          # = zeta wn + r
        rb = 0.5 * (fast_rate - slow_rate)
        fast = np.exp(-fast_rate * t_o)
        slow = np.exp(-slow_rate * t_o)
        c[over] = 0.5 * (slow + fast)
        rt = rb * t_o
        near = rt < 0.5
        s_near = fast * t_o * _expm1_over_x(2.0 * np.where(near, rt, 0.0))
        s_far = (slow - fast) / (2.0 * np.where(rb > 0, rb, 1.0))
        s[over] = np.where(near, s_near, s_far)
    return c, s


def second_order_modes(wn_radps, zeta, t_s) -> tuple[np.ndarray, np.ndarray]:
    """The lag's two modal functions ``c(t)`` and ``wn s(t)`` at times ``t_s`` for a swarm.

    ``c`` and ``s`` are those of :func:`_second_order_modes` (``e^{-zeta wn t} cos(wd t)`` and
    ``e^{-zeta wn t} sin(wd t) / wd`` underdamped, their hyperbolic forms overdamped);
    ``wn s`` is dimensionless like ``c``, so both are at most of order 1 for all ``t >= 0``.
    Every free response of the lag is a combination of the two.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (>= 0).
    t_s
        ``(m,)`` times (s, >= 0), or ``(P, m)`` per particle.

    Returns
    -------
    tuple of numpy.ndarray
        ``c`` and ``wn s``, ``(P, m)`` each.
    """
    wn, z = _check_lag(wn_radps, zeta)
    t = np.asarray(t_s, dtype=np.float64)
    c, s = _second_order_modes(wn, z, t[None, :] if t.ndim == 1 else t)
    return c, wn * s


def _one_minus_c(wn: np.ndarray, z: np.ndarray, h: float) -> np.ndarray:
    """``1 - c(h)`` without the cancellation of ``1 - c`` for ``wn h`` small; ``(P, 1)``."""
    q = (z - 1.0) * (z + 1.0)
    root = np.sqrt(np.abs(q))
    under = q < 0
    sigma = z * wn
    wd = wn * root
    out_under = -np.expm1(-sigma * h) + np.exp(-sigma * h) * 2.0 * np.sin(0.5 * wd * h) ** 2
    slow = wn / (z + root)
    fast = wn * (z + root)
    out_over = -0.5 * (np.expm1(-slow * h) + np.expm1(-fast * h))
    return np.where(under, out_under, out_over)


class FohRealization(NamedTuple):
    """The first-order-hold lag of a swarm as a two-state recursion, in modal terms.

    With ``u`` an input that is 0 at the first sample, the lag's output is
    ``v[k] = sum_{t <= k} g[k - t] u[t]`` (``g`` the differences of the step kernel of
    :func:`second_order_foh_kernel`). A realisation of it is
    ``v[k] = D u[k] + x_1[k]``, ``x[k + 1] = A x[k] + B u[k]``, ``x[0] = 0``, in the scaled
    state ``x = (y, y' / wn)``, where ``A^m = c(m dt) I + wn s(m dt) J`` with
    ``J = [[zeta, 1], [-1, -zeta]]`` (:func:`second_order_modes`). So every sequence below is
    ``alpha c(m dt) + beta wn s(m dt)``::

        g[0] = D,   g[m] = B_1 c((m-1) dt) + (J B)_1 wn s((m-1) dt)            (m >= 1)
        rho[0] = D^2 + B'QB,   rho[l] = (C~ B) c((l-1) dt) + (C~ J B) wn s((l-1) dt)   (l >= 1)

    with ``rho[l] = sum_s g[s] g[s + l]`` the autocorrelation of the impulse response, ``Q`` the
    observability Gramian (``Q = A'QA + e_1 e_1'``: the energy of the free response from a state
    is ``x'Qx``) and ``C~ = D e_1' + B'QA``.

    Attributes
    ----------
    wn, zeta
        ``(P,)``.
    D
        ``(P,)`` direct feedthrough (the step kernel's first value).
    B, JB
        ``(P, 2)``: the input vector and ``J B``; the state after inputs ``u[0..e-1]`` is
        ``B sum_m u[e-1-m] c(m dt) + JB sum_m u[e-1-m] wn s(m dt)``.
    Q
        ``(P, 2, 2)`` observability Gramian of the output ``x_1``.
    rho0, rho_c, rho_s
        ``(P,)``: ``rho[0]`` and the coefficients of ``c`` and ``wn s`` in ``rho[l >= 1]``.
    n_memory
        ``(P,)`` samples after which ``c`` and ``wn s`` are below ``1e-17``: the lag's memory.
    rate_max
        ``(P,)`` the largest pole magnitude (rad/s): ``wn`` underdamped, the fast rate
        overdamped; how fast ``c`` and ``wn s`` can change.
    """

    wn: np.ndarray
    zeta: np.ndarray
    D: np.ndarray
    B: np.ndarray
    JB: np.ndarray
    Q: np.ndarray
    rho0: np.ndarray
    rho_c: np.ndarray
    rho_s: np.ndarray
    n_memory: np.ndarray
    rate_max: np.ndarray


_MEMORY_LOG_TOL = 39.2
"""``-log`` of the relative size (about 1e-17) below which a lag's free response is forgotten."""


def foh_realization(wn_radps, zeta, dt_s: float) -> FohRealization:
    """The first-order-hold lag of a swarm as a two-state recursion (:class:`FohRealization`).

    Everything is formed from ``c(dt)``, ``wn s(dt)`` and ``1 - c(dt)`` (computed without
    cancellation), so a lag slow against the sample interval keeps its precision: the matrix
    ``N = I - A`` and the Gramian, from ``N'Q + QN - N'QN = e_1 e_1'``, never take the
    difference of two numbers close to 1.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (> 0).
    dt_s
        Sample interval (s).
    """
    wn, z = _check_lag(wn_radps, zeta)
    h = float(dt_s)
    c_h, s_h = _second_order_modes(wn, z, np.array([[h]]))
    f_h = (wn * s_h)[:, 0]
    omc = _one_minus_c(wn, z, h)[:, 0]
    w, zz = wn[:, 0], z[:, 0]
    step_h = omc - zz * f_h                       # step response S(dt)
    # N = I - A = [[n00, n01], [n10, n11]], written out per particle (2 x 2 algebra in
    # elementwise arrays: batched einsums of 2 x 2 matrices cost more than the arithmetic).
    n00, n01, n10, n11 = step_h, -f_h, f_h, omc + zz * f_h
    wh = w * h
    D = 1.0 - (2.0 * zz * omc - (2.0 * zz * zz - 1.0) * f_h) / wh
    # Van Loan's hold terms in the scaled state: x[k+1] = A x[k] + G0 u[k] + G1 (u[k+1]-u[k]);
    # shifting the state by G1 u[k] makes the recursion causal with feedthrough D.
    g1_0, g1_1 = D, step_h / wh
    b0 = step_h - (n00 * g1_0 + n01 * g1_1)       # B = G0 - N G1, G0 = (S(dt), wn s(dt))
    b1 = f_h - (n10 * g1_0 + n11 * g1_1)
    jb0, jb1 = zz * b0 + b1, -b0 - zz * b1        # J B, J = [[zeta, 1], [-1, -zeta]]
    # Lyapunov in N, N'Q + QN - N'QN = e1 e1', for the unknowns q00, q01, q11 of the
    # symmetric Gramian: rows (0, 0), (0, 1), (1, 1) of the left side.
    M = np.empty((w.size, 3, 3))
    M[:, 0, 0] = n00 * (2.0 - n00)
    M[:, 0, 1] = 2.0 * n10 * (1.0 - n00)
    M[:, 0, 2] = -n10 * n10
    M[:, 1, 0] = n01 * (1.0 - n00)
    M[:, 1, 1] = n00 + n11 - n00 * n11 - n10 * n01
    M[:, 1, 2] = n10 * (1.0 - n11)
    M[:, 2, 0] = -n01 * n01
    M[:, 2, 1] = 2.0 * n01 * (1.0 - n11)
    M[:, 2, 2] = n11 * (2.0 - n11)
    rhs = np.zeros((w.size, 3, 1))
    rhs[:, 0, 0] = 1.0
    q00, q01, q11 = np.linalg.solve(M, rhs)[:, :, 0].T
    Q = np.empty((w.size, 2, 2))
    Q[:, 0, 0], Q[:, 0, 1], Q[:, 1, 0], Q[:, 1, 1] = q00, q01, q01, q11
    qb0, qb1 = q00 * b0 + q01 * b1, q01 * b0 + q11 * b1
    # C~ = D e1' + B'QA with A = I - N
    ct0 = D + qb0 * (1.0 - n00) - qb1 * n10
    ct1 = -qb0 * n01 + qb1 * (1.0 - n11)
    rho0 = D * D + b0 * qb0 + b1 * qb1
    rho_c = ct0 * b0 + ct1 * b1
    rho_s = ct0 * jb0 + ct1 * jb1
    B = np.stack([b0, b1], axis=1)
    JB = np.stack([jb0, jb1], axis=1)
    # Memory: where e^{-rate t} (1 + wn t), a bound on |c| and |wn s|, falls below the tolerance.
    root = np.sqrt(np.abs((zz - 1.0) * (zz + 1.0)))
    rate = np.where(zz < 1.0, zz * w, w / (zz + root))
    t = _MEMORY_LOG_TOL / rate
    for _ in range(4):
        t = (_MEMORY_LOG_TOL + np.log1p(w * t)) / rate
    n_memory = np.ceil(t / h) + 2.0
    rate_max = np.where(zz < 1.0, w, w * (zz + root))
    return FohRealization(w, zz, D, B, JB, Q, rho0, rho_c, rho_s, n_memory, rate_max)


def second_order_step_response(wn_radps, zeta, dt_s: float, n: int) -> np.ndarray:
    """Continuous unit step response of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)`` at ``t = k dt``.

    ``S(t) = 1 - e^{-zeta wn t} [cos(wd t) + zeta wn sin(wd t) / wd]`` (and its overdamped and
    critical forms, see :func:`_second_order_modes`), ``(P, n)``, ``S[0] = 0``. This is the
    zero-order-hold step kernel; the lag itself uses :func:`second_order_foh_kernel`.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (>= 0).
    dt_s
        Sample interval (s).
    n
        Number of samples.
    """
    wn, z = _check_lag(wn_radps, zeta)
    t = np.arange(n, dtype=np.float64)[None, :] * float(dt_s)
    c, s = _second_order_modes(wn, z, t)
    return 1.0 - c - (z * wn) * s


def second_order_foh_kernel(wn_radps, zeta, dt_s: float, n: int) -> np.ndarray:
    """First-order-hold (triangle-hold) step kernel of ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``.

    ``K[j]`` is the output at ``t_j`` when the input rises linearly from 0 at ``t_{-1}`` to 1 at
    ``t_0`` and stays there: the mean of the continuous step response ``S`` over
    ``[t_j, t_{j+1}]``. With it, :func:`apply_response` is exact for inputs that are linear
    between samples. In closed form, with the error ``e = 1 - S`` and its antiderivative
    ``E = (e' + 2 zeta wn e) / wn^2 = (2 zeta / wn) c + (2 zeta^2 - 1) s`` (``E' = -e`` follows
    from the ODE; ``c``, ``s`` from :func:`_second_order_modes`)::

        K[j] = 1 - (E(t_j) - E(t_{j+1})) / dt

    Properties: ``K[0]``, the mean of ``S`` over the first interval, is the direct feedthrough
    (``1 - 2 zeta / (wn dt)`` for a fast lag), so ``K -> 1`` and the lag vanishes as
    ``wn -> inf``; ``K[j] -> 1`` (unit DC gain) for a damped lag; the poles are the exact
    ``e^{p dt}``.

    Parameters
    ----------
    wn_radps, zeta
        ``(P,)`` natural frequencies (rad/s, > 0) and damping ratios (>= 0).
    dt_s
        Sample interval (s).
    n
        Number of samples.

    Returns
    -------
    numpy.ndarray
        ``(P, n)``.
    """
    wn, z = _check_lag(wn_radps, zeta)
    dt = float(dt_s)
    t = np.arange(n + 1, dtype=np.float64)[None, :] * dt
    c, s = _second_order_modes(wn, z, t)
    E = (2.0 * z / wn) * c + (2.0 * z * z - 1.0) * s
    return 1.0 - (E[:, :-1] - E[:, 1:]) / dt


def apply_response(u: np.ndarray, step_kernel: np.ndarray) -> np.ndarray:
    """Pass ``u`` through the linear system whose hold step kernel is ``step_kernel``.

    The system starts at rest in steady state with the first sample (``y[0] = u[0]``); each
    input increment ``du[i] = u[i] - u[i-1]`` contributes ``du[i] K[k - i]`` to ``y[k]``:
    ``y[k] = u[0] + sum_{i<=k} du[i] K[k - i]``, one FFT convolution per particle along the
    sample axis. ``K`` fixes the hold: :func:`second_order_foh_kernel` (the lag's, input linear
    between samples, ``K[0]`` the direct feedthrough) or :func:`second_order_step_response`
    (zero-order hold, ``K[0] = 0``: one sample of delay).

    Parameters
    ----------
    u
        ``(P, n)`` or ``(P, n, k)`` (broadcastable: a leading 1 is fine) signals, samples on axis 1.
    step_kernel
        ``(P, n)`` step kernels.
    """
    u = np.asarray(u, dtype=np.float64)
    n = u.shape[1]
    K = step_kernel[:, :n]
    if u.ndim == 3:
        K = K[:, :, None]
    du = np.diff(u, axis=1, prepend=u[:, :1])
    nfft = scipy.fft.next_fast_len(2 * n - 1, real=True)
    spec = scipy.fft.rfft(du, nfft, axis=1) * scipy.fft.rfft(K, nfft, axis=1)
    conv = scipy.fft.irfft(spec, nfft, axis=1)[:, :n]
    return u[:, :1] + conv


def naive_lag(u: np.ndarray, wn: float, zeta: float, dt_s: float) -> np.ndarray:
    """``u`` through ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``, one sample at a time.

    First-order-hold discretisation: the input is taken linear between samples, and the exact
    state transition over one interval is read off the matrix exponential of the system
    augmented with the input and its slope (Van Loan)::

        expm(dt [[A, B, 0], [0, 0, 1], [0, 0, 0]]) = [[Ad, G0, G1], [0, 1, dt], [0, 0, 1]]
        x[k+1] = Ad x[k] + G0 u[k] + G1 (u[k+1] - u[k]) / dt

    started at rest in steady state with ``u[0]``; the output is the first state.
    """
    A = np.array([[0.0, 1.0], [-wn * wn, -2.0 * zeta * wn]])
    B = np.array([0.0, wn * wn])
    M = np.zeros((4, 4))
    M[:2, :2] = A
    M[:2, 2] = B
    M[2, 3] = 1.0
    E = scipy.linalg.expm(M * dt_s)
    a11, a12, a21, a22 = (float(E[0, 0]), float(E[0, 1]), float(E[1, 0]), float(E[1, 1]))
    g01, g02 = float(E[0, 2]), float(E[1, 2])
    g11, g12 = float(E[0, 3]) / dt_s, float(E[1, 3]) / dt_s
    values = [float(v) for v in u]
    y = [0.0] * len(values)
    x1, x2 = values[0], 0.0
    for k, uk in enumerate(values):
        y[k] = x1
        slope = (values[k + 1] - uk) if k + 1 < len(values) else 0.0
        x1, x2 = (a11 * x1 + a12 * x2 + g01 * uk + g11 * slope,
                  a21 * x1 + a22 * x2 + g02 * uk + g12 * slope)
    return np.array(y)


def check_delay(tau_s, zeta) -> tuple[np.ndarray, np.ndarray]:
    """A lag given by its mean delay, checked: ``(tau, zeta)`` as ``(P,)`` float arrays (copies).

    Raises
    ------
    ValueError
        ``tau`` and ``zeta`` of different lengths, a ``tau`` not finite or negative, or a
        ``zeta`` not finite and positive where ``tau > 0`` (at ``tau = 0`` there is no lag and
        ``zeta`` is not read).
    """
    tau = np.array(tau_s, dtype=np.float64).ravel()
    z = np.array(zeta, dtype=np.float64).ravel()
    if tau.shape != z.shape:
        raise ValueError(f"tau and zeta must be the same length, got {tau.size} and {z.size}")
    if not (np.all(np.isfinite(tau)) and np.all(tau >= 0)):
        raise ValueError(f"lag delay tau must be finite and >= 0 s, got {tau}")
    lagging = tau > 0
    if not (np.all(np.isfinite(z[lagging])) and np.all(z[lagging] > 0)):
        raise ValueError(f"lag damping ratio zeta must be finite and > 0 where the delay tau > 0, "
                         f"got {z[lagging]}")
    return tau, z


def lag_kernel_from_delay(tau_s, zeta, dt_s: float, n: int) -> np.ndarray:
    """First-order-hold step kernel of the lag given by its mean delay ``tau = 2 zeta / wn``.

    ``tau = 0`` is no lag: the kernel is exactly 1 throughout, so :func:`apply_response` returns
    its input and the lagged model is its static base (not merely close to it, as ``wn -> inf``
    would be). For ``tau > 0`` it is :func:`second_order_foh_kernel` at ``wn = 2 zeta / tau``,
    which tends to that identity continuously as ``tau -> 0`` (its feedthrough is
    ``1 - tau / dt`` for a sub-sample delay).

    Parameters
    ----------
    tau_s
        ``(P,)`` mean delays (s, >= 0).
    zeta
        ``(P,)`` damping ratios (> 0 where ``tau > 0``; ignored where ``tau = 0``).
    dt_s
        Sample interval (s).
    n
        Number of samples.

    Returns
    -------
    numpy.ndarray
        ``(P, n)``.
    """
    tau, z = check_delay(tau_s, zeta)
    lagging = tau > 0
    out = np.ones((tau.size, int(n)))
    if lagging.any():
        out[lagging] = second_order_foh_kernel(2.0 * z[lagging] / tau[lagging], z[lagging], dt_s, n)
    return out
