"""A model's output dynamics as a discrete state-space filter, for code outside hitchfit.

hitchfit applies a model's dynamics by convolving the input increments with the model's step
kernel (:meth:`~model.hitch.HitchModel.response_kernel`, :func:`~model.hitch.apply_response`).
A Simulink or MATLAB user needs a recursion instead. :func:`discrete_filter` finds one from the
kernel alone, so it follows whatever parametrisation and discretisation the model uses: the
impulse response of the kernel's system (``h[0] = K[0]``, ``h[j] = K[j] - K[j-1]``) is realised
by the Ho-Kalman (eigensystem realisation) construction from the SVD of its Hankel matrix, at the
lowest order whose step response reproduces the kernel over the whole run to
:data:`KERNEL_TOLERANCE`. The recursion, from rest at the first input sample, is::

    w[k] = u[k] - u[0]
    y[k] = u[0] + C s[k] + D w[k],   s[k+1] = A s[k] + B w[k],   s[0] = 0

which is :func:`~model.hitch.apply_response` of ``u`` with the kernel (``y[0] = u[0]``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["KERNEL_TOLERANCE", "MAX_ORDER", "DiscreteFilter", "discrete_filter"]

KERNEL_TOLERANCE = 1e-10
"""Largest absolute difference between the realised and the model's step kernel (the kernel's DC
gain is 1, so this is relative to the output's step)."""

MAX_ORDER = 8
"""Highest state dimension tried."""

HANKEL_ROWS = 200
"""Rows (and columns) of the Hankel matrix: long enough that a slow lag's decay shows in it."""


@dataclass(frozen=True)
class DiscreteFilter:
    """``s[k+1] = A s[k] + B w[k]``, ``y[k] = C s[k] + D w[k]`` at sample interval ``dt_s``.

    Attributes
    ----------
    A, B, C, D
        ``(r, r)``, ``(r,)``, ``(r,)`` and a scalar; ``r`` may be 0 (no dynamics left: ``y = D w``).
    dt_s
        The sample interval it is valid for.
    kernel_error
        Largest absolute difference between its step response and the model's kernel.
    """

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    D: float
    dt_s: float
    kernel_error: float

    @property
    def order(self) -> int:
        return int(self.B.size)

    def impulse(self, n: int) -> np.ndarray:
        """The first ``n`` samples of its impulse response."""
        h = np.zeros(n)
        h[0] = self.D
        s = self.B.copy()
        for j in range(1, n):
            h[j] = self.C @ s
            s = self.A @ s
        return h

    def apply(self, u: np.ndarray) -> np.ndarray:
        """The recursion of the module docstring on one signal ``u`` ``(n,)``."""
        u = np.asarray(u, dtype=np.float64)
        w = u - u[0]
        y = np.empty_like(u)
        s = np.zeros(self.order)
        for k in range(u.size):
            y[k] = self.C @ s + self.D * w[k]
            s = self.A @ s + self.B * w[k]
        return u[0] + y


def _realise(markov: np.ndarray, order: int, rows: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    H0 = np.array([markov[i: i + rows] for i in range(rows)])
    H1 = np.array([markov[i + 1: i + 1 + rows] for i in range(rows)])
    U, s, Vt = np.linalg.svd(H0)
    r = order
    root = np.sqrt(s[:r])
    Ur, Vr = U[:, :r], Vt[:r, :].T
    A = (Ur.T @ H1 @ Vr) / np.outer(root, root)
    B = root * Vt[:r, 0]
    C = U[0, :r] * root
    return A, B, C


def discrete_filter(model, theta_dyn, dt_s: float, n: int) -> DiscreteFilter | None:
    """The recursion of ``model``'s output dynamics at ``theta_dyn`` for runs of ``n`` samples
    at ``dt_s``, or ``None`` for a model without dynamics.

    Parameters
    ----------
    model
        A :class:`~model.hitch.HitchModel`.
    theta_dyn
        ``(n_dynamic,)`` values of its dynamic parameters (model order).
    dt_s, n
        Sample interval and the length over which the recursion must reproduce the kernel.

    Raises
    ------
    ValueError
        No filter of order up to :data:`MAX_ORDER` reproduces the kernel to
        :data:`KERNEL_TOLERANCE` (the dynamics are not a low-order linear system).
    """
    if not model.n_dynamic:
        return None
    theta_dyn = np.atleast_2d(np.asarray(theta_dyn, dtype=np.float64))
    n = max(int(n), 4 * MAX_ORDER + 4)
    K = np.asarray(model.response_kernel(theta_dyn, float(dt_s), n), dtype=np.float64)[0]
    h = np.diff(K, prepend=0.0)
    markov = h[1:]
    rows = min(HANKEL_ROWS, (markov.size - 1) // 2)
    best = None
    for order in range(0, MAX_ORDER + 1):
        if order == 0:
            A, B, C = np.zeros((0, 0)), np.zeros(0), np.zeros(0)
        else:
            A, B, C = _realise(markov, order, rows)
        f = DiscreteFilter(A, B, C, float(h[0]), float(dt_s), 0.0)
        err = float(np.max(np.abs(np.cumsum(f.impulse(n)) - K)))
        if best is None or err < best.kernel_error:
            best = DiscreteFilter(A, B, C, float(h[0]), float(dt_s), err)
        if err <= KERNEL_TOLERANCE:
            return best
    raise ValueError(
        f"the dynamics of model {model.name!r} at {theta_dyn[0].tolist()} are not reproduced by a "
        f"linear filter of order up to {MAX_ORDER} (best: {best.kernel_error:.3g} off the step "
        "kernel); they cannot be exported as a recursion")
