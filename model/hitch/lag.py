"""The mathematics of the second-order response lag ``wn^2 / (s^2 + 2 zeta wn s + wn^2)``.

Closed-form step responses and first-order-hold step kernels for a whole swarm of ``(wn, zeta)``
at once, the FFT convolution that applies a kernel, and a plain sample-by-sample reference
(:func:`naive_lag`) for tests. :class:`model.hitch.lagged.LaggedModel` puts it behind a model.
"""

from __future__ import annotations

import numpy as np
import scipy.fft
import scipy.linalg

__all__ = [
    "apply_response",
    "lag_kernel_from_delay",
    "naive_lag",
    "second_order_foh_kernel",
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

    ``wn``, ``z`` are ``(P, 1)``, ``t`` ``(1, m)``; returns two ``(P, m)`` arrays.
    """
    c = np.empty((wn.shape[0], t.shape[1]))
    s = np.empty_like(c)
    q = (z - 1.0) * (z + 1.0)
    root = np.sqrt(np.abs(q))
    under = (q < 0).ravel()
    if under.any():
        w, zu = wn[under], z[under]
        wd = w * root[under]
        decay = np.exp(-zu * w * t)
        angle = wd * t
        c[under] = decay * np.cos(angle)
        # sin(wd t) / wd, not zeta / sqrt(1 - zeta^2): no blow-up as zeta -> 1 (wd -> 0)
        s[under] = decay * np.where(wd > 0, np.sin(angle) / np.where(wd > 0, wd, 1.0), t)
    over = ~under
    if over.any():
        w, zo, ro = wn[over], z[over], root[over]
        slow_rate = w / (zo + ro)          # = zeta wn - r, without the cancellation
        fast_rate = w * (zo + ro)          # = zeta wn + r
        rb = 0.5 * (fast_rate - slow_rate)
        fast = np.exp(-fast_rate * t)
        slow = np.exp(-slow_rate * t)
        c[over] = 0.5 * (slow + fast)
        rt = rb * t
        near = rt < 0.5
        s_near = fast * t * _expm1_over_x(2.0 * np.where(near, rt, 0.0))
        s_far = (slow - fast) / (2.0 * np.where(rb > 0, rb, 1.0))
        s[over] = np.where(near, s_near, s_far)
    return c, s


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
    tau = np.asarray(tau_s, dtype=np.float64).ravel()
    z = np.asarray(zeta, dtype=np.float64).ravel()
    if tau.shape != z.shape:
        raise ValueError(f"tau and zeta must be the same length, got {tau.size} and {z.size}")
    if not (np.all(np.isfinite(tau)) and np.all(tau >= 0)):
        raise ValueError(f"lag delay tau must be finite and >= 0 s, got {tau}")
    lagging = tau > 0
    if not (np.all(np.isfinite(z[lagging])) and np.all(z[lagging] > 0)):
        raise ValueError(f"lag damping ratio zeta must be finite and > 0 where the delay tau > 0, "
                         f"got {z[lagging]}")
    out = np.ones((tau.size, int(n)))
    if lagging.any():
        out[lagging] = second_order_foh_kernel(2.0 * z[lagging] / tau[lagging], z[lagging], dt_s, n)
    return out
