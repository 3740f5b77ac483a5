"""Local refinement from the swarm's best, and what the data say about each coefficient.

:func:`polish` runs :func:`scipy.optimize.least_squares` on the weighted residual from the PSO
best (for a linear objective, :func:`scipy.optimize.lsq_linear` on its ``k``-row factor:
Gauss-Newton on a quadratic is exact), in the swarm's scaled coordinates (each free parameter's search bounds mapped to
``[-1, 1]``, by their logarithm for the parameters the swarm searched in log space), so the trust
region treats coefficients of very different magnitudes alike. Linear parameters are unbounded
there (the swarm's box is a search aid, not a constraint); nonlinear ones keep their bounds (they
carry physical limits, e.g. a positive natural frequency).

:func:`profiled_polish` is the polish of a model whose cost at fixed nonlinear parameters is a
linear least-squares problem its simulator's normal equations solve cheaply (the lagged model's
fast path, :mod:`model.lag_statistics`): variable projection. It minimises over the nonlinear
parameters alone the profiled cost ``min_linear cost(linear, nonlinear)`` that the separable
objective returns for a batch of points (bounded quasi-Newton, L-BFGS-B, each gradient by
central differences evaluated in the same vectorised call as the point), then evaluates the
result once on the exact path: the linear coefficients by least squares on the lagged design
columns at the polished nonlinear values, the cost from the simulator's predictions, and the
Jacobian the standard errors need (the design columns for the linear coefficients, central
differences of the predictions for the nonlinear ones, one batched call).

:func:`uncertainty` turns the Jacobian at the result into standard errors and a correlation
matrix, ``cov = s^2 (J'J)^-1`` with the residual variance ``s^2 = SSE / (n - p)``. Residuals of a
hitch-force fit are a smooth time series, not white noise: neighbouring samples carry almost the
same information, and ``n`` overstates the evidence. The covariance is therefore inflated by the
AR(1) factor ``(1 + rho) / (1 - rho)`` of the residual's lag-1 autocorrelation ``rho`` (1 for
white residuals), which also keeps the errors from shrinking merely because a run was sampled at
1 kHz instead of 40 Hz. :func:`identifiability_warnings` says in words when coefficients cannot be
told apart.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares, lsq_linear, minimize

__all__ = [
    "CONDITION_WARN",
    "CORRELATION_WARN",
    "PolishOutcome",
    "Uncertainty",
    "identifiability_warnings",
    "polish",
    "profiled_polish",
    "uncertainty",
]

CORRELATION_WARN = 0.99
"""|correlation| above which two coefficients are reported as not separately identifiable."""

CONDITION_WARN = 1e3
"""Condition number of the column-equilibrated Jacobian above which the fit is reported as
ill-conditioned (Belsley's collinearity diagnostics call 30-100 strong dependence)."""


@dataclass(frozen=True)
class PolishOutcome:
    """Result of :func:`polish`.

    Attributes
    ----------
    theta_free
        The kept free vector (polished, or the start if polishing made it worse).
    cost_rms_N, cost_before_rms_N
        Objective (full residual) at ``theta_free`` and at the start.
    accepted
        Whether the polished point was kept.
    success, message, nfev
        From :func:`scipy.optimize.least_squares`.
    jacobian
        Jacobian of the weighted residual in native units at ``theta_free``: ``(n, n_free)``, or
        for a linear model its ``(n_free, n_free)`` triangular factor with the same ``J'J``.
    profiled_cost_rms_N
        :func:`profiled_polish` only: the profiled cost (the fast normal equations') at the
        polished nonlinear values; ``None`` otherwise.
    fast_path_cost_error
        :func:`profiled_polish` only: relative difference of ``profiled_cost_rms_N`` from the
        exact cost of the polished point (``None`` otherwise, or when the start was kept).
    """

    theta_free: np.ndarray
    cost_rms_N: float
    cost_before_rms_N: float
    accepted: bool
    success: bool
    message: str
    nfev: int
    jacobian: np.ndarray
    profiled_cost_rms_N: float | None = None
    fast_path_cost_error: float | None = None


@dataclass(frozen=True)
class Uncertainty:
    """Standard errors and correlations of the free coefficients.

    Attributes
    ----------
    std_errors
        ``(n_free,)``, ``nan`` where the Jacobian is singular.
    covariance, correlation
        ``(n_free, n_free)``.
    condition_number
        Of the Jacobian with unit-norm columns (``inf`` when singular).
    smallest_direction
        Unit right-singular vector of that Jacobian for its smallest singular value: the
        combination of coefficients the data determine worst.
    lag1_autocorrelation
        Of the residual (pooled over runs, each demeaned).
    inflation
        Factor applied to the covariance, ``(1 + rho) / (1 - rho)`` for ``rho > 0``, else 1.
    dof
        ``n - p`` used for the residual variance.
    pseudo_covariance
        The covariance from the pseudo-inverse of ``J'J`` (equal to ``covariance`` when the
        Jacobian is well conditioned; finite when it is singular): the variance ``g' C g`` of a
        combination ``g`` the data do determine (orthogonal to the null directions) is still
        right.
    """

    std_errors: np.ndarray
    covariance: np.ndarray
    correlation: np.ndarray
    condition_number: float
    smallest_direction: np.ndarray
    lag1_autocorrelation: float
    inflation: float
    dof: int
    pseudo_covariance: np.ndarray | None = None


def polish(
    objective,
    theta0_free: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    bounded: np.ndarray | None = None,
    log: np.ndarray | None = None,
    max_nfev: int | None = None,
) -> PolishOutcome:
    """Refine ``theta0_free`` by least squares on ``objective.residual``.

    Parameters
    ----------
    objective
        An :mod:`optim.objective` evaluator (``residual``, ``jacobian``, ``cost_full``).
    theta0_free
        Start (the PSO best), free parameters in layout order.
    lower, upper
        The free parameters' search bounds (define the scaling; enforced where ``bounded``).
    bounded
        Boolean mask of the free parameters whose bounds are enforced (default none).
    log
        Boolean mask of the free parameters refined by their logarithm (positive bounds, e.g.
        the ones :func:`optim.pso.log_scaled` picks for the swarm); they must be ``bounded``.
    max_nfev
        Evaluation budget (scipy's default when ``None``).
    """
    theta0 = np.asarray(theta0_free, dtype=np.float64)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    bounded = np.zeros(theta0.size, bool) if bounded is None else np.asarray(bounded, bool)
    log = np.zeros(theta0.size, bool) if log is None else np.asarray(log, bool)
    if np.any(log & ~(bounded & (lower > 0))):
        raise ValueError("parameters refined by their logarithm need positive, enforced bounds")
    lo_s = np.where(log, np.log(np.where(log, lower, 1.0)), lower)
    hi_s = np.where(log, np.log(np.where(log, upper, 1.0)), upper)
    mid, half = 0.5 * (hi_s + lo_s), 0.5 * (hi_s - lo_s)
    lb = np.where(bounded, -1.0, -np.inf)
    ub = np.where(bounded, 1.0, np.inf)

    def to_theta(u: np.ndarray) -> np.ndarray:
        s = mid + half * u
        return np.where(log, np.exp(np.where(log, s, 0.0)), s)

    def dtheta_du(u: np.ndarray) -> np.ndarray:
        return np.where(log, to_theta(u) * half, half)

    s0 = np.where(log, np.log(np.where(log, np.maximum(theta0, lower), 1.0)), theta0)
    u0 = (s0 - mid) / half
    u0 = np.where(bounded, np.clip(u0, -1.0 + 1e-9, 1.0 - 1e-9), u0)

    def fun(u: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            r = objective.polish_residual(to_theta(u))
        return np.where(np.isfinite(r), r, 1e15)

    exact = objective.polish_jacobian(theta0)
    jac = "2-point" if exact is None else (lambda u: exact * dtheta_du(u))
    cost_before = objective.cost_full(theta0)
    target = getattr(objective, "reduced_target", None)
    if target is not None and not log.any():
        # A linear objective on its k-row factor: Gauss-Newton is exact, so the polish is the
        # bounded least squares of those rows, solved directly (the start does not matter).
        res = _linear_polish(exact * half, target - exact @ mid, lb, ub)
    else:
        res = least_squares(fun, u0, jac=jac, bounds=(lb, ub), method="trf", x_scale=1.0,
                            max_nfev=max_nfev, ftol=1e-12, xtol=1e-12, gtol=1e-12)
    theta = to_theta(res.x)
    cost_after = objective.cost_full(theta)
    accepted = bool(np.isfinite(cost_after) and cost_after <= cost_before)
    kept = theta if accepted else theta0
    if exact is not None:
        J = exact
    elif accepted:
        J = np.asarray(res.jac) / dtheta_du(res.x)
    else:
        J = _numerical_jacobian(objective, kept, np.where(log, np.abs(kept) * half, half))
    return PolishOutcome(
        theta_free=kept,
        cost_rms_N=cost_after if accepted else cost_before,
        cost_before_rms_N=cost_before,
        accepted=accepted,
        success=bool(res.success),
        message=str(res.message),
        nfev=int(getattr(res, "nfev", None) or getattr(res, "nit", 0)),
        jacobian=J,
    )


PROFILE_STEP = 1e-6
"""Central-difference step of the profiled cost's gradient and of the exact Jacobian's
nonlinear columns, in the polish's scaled coordinates (each bound pair mapped to ``[-1, 1]``)."""


PROFILE_FTOL = 1e-11
"""L-BFGS-B's relative reduction of the profiled mean square below which the polish stops
(5e-12 of the cost: the fast normal equations agree with the convolution to about 1e-13 near a
fit's optimum, so a tighter tolerance only chases rounding, and the line search then fails)."""


NEIGHBOUR_RADII = (1e-4, 1e-3, 1e-2)
"""Distances (scaled coordinates) of the points that decide whether the search has converged
(none lower) or stopped short (it goes on from the lowest)."""


ZERO_SCALE = 1e-3
"""A parameter whose bounds start at 0 (the lag's delay) is refined by ``asinh(x / s)`` with
``s`` this fraction of its upper bound: linear near 0 (so 0 itself is an ordinary point) and
logarithmic above ``s``, where a fit's delays lie (a few ms to tens of ms against a bound of
about a second; on a linear scale they would fill a hundredth of the box)."""


class _Scaled:
    """The scaled coordinates of :func:`profiled_polish`: ``[lower, upper]`` to ``[-1, 1]``, by
    the logarithm where ``log``, by ``asinh`` (:data:`ZERO_SCALE`) where the bounds start at
    0, linearly otherwise."""

    def __init__(self, lower: np.ndarray, upper: np.ndarray, log: np.ndarray):
        self.log = np.asarray(log, bool)
        self.zero = ~self.log & (lower == 0) & (upper > 0)
        self.scale = np.where(self.zero, ZERO_SCALE * upper, 1.0)
        lo_s = np.where(self.log, np.log(np.where(self.log, lower, 1.0)), lower)
        hi_s = np.where(self.log, np.log(np.where(self.log, upper, 1.0)), upper)
        hi_s = np.where(self.zero, np.arcsinh(upper / self.scale), hi_s)
        self.mid, self.half = 0.5 * (hi_s + lo_s), 0.5 * (hi_s - lo_s)

    def to_native(self, u: np.ndarray) -> np.ndarray:
        s = self.mid + self.half * u
        return np.where(self.log, np.exp(np.where(self.log, s, 0.0)),
                        np.where(self.zero, self.scale * np.sinh(s), s))

    def to_unit(self, x: np.ndarray, lower: np.ndarray) -> np.ndarray:
        s = np.where(self.log, np.log(np.where(self.log, np.maximum(x, lower), 1.0)),
                     np.where(self.zero, np.arcsinh(np.maximum(x, 0.0) / self.scale), x))
        return np.clip((s - self.mid) / self.half, -1.0, 1.0)


def _neighbours(u: np.ndarray, radii: tuple[float, ...]) -> np.ndarray:
    """``u`` and the points at each of ``radii`` along every coordinate and every diagonal
    (both signs), kept inside ``[-1, 1]``."""
    d = u.size
    dirs = [np.eye(d)[i] * sign for i in range(d) for sign in (1.0, -1.0)]
    if d == 2:
        dirs += [np.array([a, b]) / np.sqrt(2.0) for a in (1.0, -1.0) for b in (1.0, -1.0)]
    pts = [u] + [u + r * v for r in radii for v in dirs]
    return np.clip(np.array(pts), -1.0, 1.0)


def _stencil(u: np.ndarray, h: float) -> np.ndarray:
    """``(1 + 2 d, d)``: ``u`` and ``u +- h e_i`` kept inside ``[-1, 1]`` (one-sided at a bound)."""
    d = u.size
    pts = np.repeat(u[None, :], 1 + 2 * d, axis=0)
    for i in range(d):
        pts[1 + 2 * i, i] = min(u[i] + h, 1.0)
        pts[2 + 2 * i, i] = max(u[i] - h, -1.0)
    return pts


def _differences(values: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Central (or one-sided) differences along each coordinate from :func:`_stencil`'s points
    and the values there (first axis), over the scaled coordinate's step."""
    d = pts.shape[1]
    out = []
    for i in range(d):
        step = pts[1 + 2 * i, i] - pts[2 + 2 * i, i]
        out.append((values[1 + 2 * i] - values[2 + 2 * i]) / step)
    return np.array(out)


def profiled_polish(
    separable,
    evaluator,
    theta0_free: np.ndarray,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    log: np.ndarray | None = None,
    max_iterations: int = 200,
) -> PolishOutcome:
    """Refine ``theta0_free`` by variable projection: over the free nonlinear parameters only.

    The profiled cost ``min_linear cost`` at given nonlinear values is ``separable``'s (the
    simulator's normal equations, the lag's fast path); it is minimised by
    :func:`scipy.optimize.minimize` (L-BFGS-B: the nonlinear parameters are bounded, their
    few dimensions need no more than a quasi-Newton model, and each gradient is central
    differences evaluated with the point in one batched call) in scaled coordinates (each
    bound pair mapped to ``[-1, 1]``: by the logarithm where ``log``, by ``asinh`` where the
    bounds start at 0, :data:`ZERO_SCALE`). The result is evaluated once on the exact path: the free linear
    coefficients by least squares on the weighted lagged design at the polished nonlinear
    values (the exact optimum there), the cost by ``evaluator.cost_full`` (the simulator's
    predictions), and the Jacobian (design columns; central differences of the predictions
    for the nonlinear parameters). The start is kept if the result is not lower.

    Parameters
    ----------
    separable
        A :class:`optim.objective.SeparableObjective` of the layout (its free linear parameters
        must be unbounded: the per-point least squares knows no bounds).
    evaluator
        The exact evaluator of the same layout (:class:`optim.objective.SimulatorObjective`).
    theta0_free
        Start, free parameters in layout order (only its nonlinear values matter but for the
        start's own cost, which is kept if nothing lower is found).
    lower, upper
        The free parameters' search bounds (the nonlinear ones' are enforced).
    log
        Boolean mask (free parameters) of those refined by their logarithm.
    max_iterations
        L-BFGS-B's iteration limit.
    """
    theta0 = np.asarray(theta0_free, dtype=np.float64)
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    log = np.zeros(theta0.size, bool) if log is None else np.asarray(log, bool)
    layout = separable.layout
    free = layout.free.tolist()
    nl = np.array([free.index(i) for i in separable.search_index], dtype=int)
    lin = np.array([k for k in range(theta0.size) if k not in set(nl.tolist())], dtype=int)
    if np.any(log[nl] & ~(lower[nl] > 0)):
        raise ValueError("parameters refined by their logarithm need positive bounds")
    scaled = _Scaled(lower[nl], upper[nl], log[nl])
    cost_before = evaluator.cost_full(theta0)
    u0 = scaled.to_unit(theta0[nl], lower[nl])
    # The profiled mean square relative to the start's, so the tolerances are relative.
    norm = max(cost_before, 1e-300) ** 2
    nfev = 0

    def profiled(pts: np.ndarray) -> np.ndarray:
        nonlocal nfev
        nfev += pts.shape[0]
        with np.errstate(all="ignore"):
            c = np.asarray(separable(scaled.to_native(pts)), dtype=np.float64)
        return np.where(np.isfinite(c), c * c / norm, np.inf)

    def fun(u: np.ndarray) -> tuple[float, np.ndarray]:
        pts = _stencil(np.clip(u, -1.0, 1.0), PROFILE_STEP)
        f = profiled(pts)
        if not np.all(np.isfinite(f)):
            return float("inf") if not np.isfinite(f[0]) else float(f[0]), np.zeros(u.size)
        return float(f[0]), _differences(f, pts)

    u, success, message, checked = u0, False, "", False
    for _ in range(4):
        res = minimize(fun, u, jac=True, method="L-BFGS-B", bounds=[(-1.0, 1.0)] * u0.size,
                       options={"maxiter": max_iterations, "ftol": PROFILE_FTOL, "gtol": 1e-9})
        u, success, message = np.clip(res.x, -1.0, 1.0), bool(res.success), str(res.message)
        # L-BFGS-B stops on a small relative reduction, which a crawl along a curved valley
        # also gives, and its line search fails where the gradient (differences of a cost
        # known to about 1e-13) meets rounding: either way the point has converged only if
        # no neighbour is lower, and else the search goes on from the lowest.
        pts = _neighbours(u, NEIGHBOUR_RADII)
        f = profiled(pts)
        j = int(np.argmin(f))
        if not f[j] < f[0] * (1.0 - PROFILE_FTOL):
            checked = True
            break
        u = pts[j]
    if checked and not success:
        success = True
        message += (" (no point within the neighbourhood checked is lower: converged to "
                    "rounding)")
    x = scaled.to_native(u)
    theta = separable.assemble(x[None, :])[0]
    # cost_after: the norm of the evaluator's residual there, as its cost_full computes it
    theta, J, steps, cost_after = _exact_refinement(separable, evaluator, theta, lin, nl,
                                                    scaled, lower[nl], upper[nl])
    accepted = bool(np.isfinite(cost_after) and cost_after <= cost_before)
    kept = theta if accepted else theta0
    if not accepted:
        J = _exact_jacobian(separable, evaluator, kept, lin, nl, scaled, lower[nl])
    profiled_cost = float(separable(kept[nl][None, :])[0])
    names = ", ".join(layout.names[i] for i in separable.search_index)
    error = abs(profiled_cost - cost_after) / cost_after if accepted and cost_after > 0 else None
    return PolishOutcome(
        theta_free=kept,
        cost_rms_N=cost_after if accepted else cost_before,
        cost_before_rms_N=cost_before,
        accepted=accepted,
        success=success,
        message=(f"variable projection over {names} (L-BFGS-B): {message}"
                 + (f"; then {steps} Gauss-Newton step{'s' if steps > 1 else ''} on the exact "
                    "residual" if steps else "")
                 + ("" if error is None else
                    f"; profiled cost {error:.1e} from the exact evaluation")),
        nfev=nfev,
        jacobian=J,
        profiled_cost_rms_N=profiled_cost,
        fast_path_cost_error=error,
    )


EXACT_STEPS = 10
"""Most Gauss-Newton steps on the exact residual after the profile's minimum."""

STATIONARY_RTOL = 1e-10
"""Relative reduction of the exact cost^2 a Gauss-Newton step predicts below which the point is
taken as the exact problem's stationary point (no step is tried)."""


def _exact_jacobian(separable, evaluator, theta: np.ndarray, lin: np.ndarray, nl: np.ndarray,
                    scaled: _Scaled, lower_nl: np.ndarray) -> np.ndarray:
    """The weighted residual's Jacobian at ``theta`` (free layout order, native units): the
    weighted design columns for the linear coefficients, central differences of the
    predictions for the nonlinear ones."""
    A, _ = _weighted_design(separable, evaluator, theta, lin)
    J = np.empty((A.shape[0], theta.size))
    J[:, lin] = A
    J[:, nl] = _nonlinear_columns(evaluator, theta, nl, scaled, lower_nl)
    return J


def _exact_refinement(separable, evaluator, theta: np.ndarray, lin: np.ndarray, nl: np.ndarray,
                      scaled: _Scaled, lower_nl: np.ndarray, upper_nl: np.ndarray):
    """From the profile's minimum: the linear coefficients by least squares on the exact design
    there, then Gauss-Newton on the exact residual while a step predicts a reduction above
    :data:`STATIONARY_RTOL` and achieves one (halved up to three times; nonlinear values kept in
    their bounds; the linear coefficients solved again at each new point, so the point stays
    on the profile). Returns the point, the Jacobian there, the steps taken and the cost.

    Normally no step is taken: the predicted reduction certifies that the profile's minimum is
    the exact problem's stationary point. The steps matter where the profile is known only to
    about 1e-10 (a nearly collinear design, whose coefficients cancel) and its minimisation
    stops short in a narrow valley, which Gauss-Newton on the residual crosses.
    """
    def at(point: np.ndarray):
        # the exact optimum of the linear coefficients at the point's nonlinear values, and
        # the Jacobian there
        point = point.copy()
        A, t = _weighted_design(separable, evaluator, point, lin)
        if lin.size:
            point[lin] = np.linalg.lstsq(A, t, rcond=None)[0]
        J = np.empty((A.shape[0], point.size))
        J[:, lin] = A
        J[:, nl] = _nonlinear_columns(evaluator, point, nl, scaled, lower_nl)
        r = evaluator.residual(point)
        return point, J, r, float(r @ r)

    theta, J, r, sq = at(theta)
    steps = 0
    for _ in range(EXACT_STEPS):
        delta = np.linalg.lstsq(J, -r, rcond=None)[0]
        predicted = sq - float(np.sum((r + J @ delta) ** 2))
        if not predicted > STATIONARY_RTOL * sq:
            break
        for _ in range(4):
            trial = theta + delta
            trial[nl] = np.clip(trial[nl], lower_nl, upper_nl)
            with np.errstate(all="ignore"):
                r_new = evaluator.residual(trial)
            sq_new = float(r_new @ r_new)
            if np.isfinite(sq_new) and sq_new < sq:
                break
            delta = 0.5 * delta
        else:
            break
        theta, J, r, sq = at(trial)
        steps += 1
    return theta, J, steps, float(np.sqrt(sq))


def _weighted_design(separable, evaluator, theta_free: np.ndarray,
                     lin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``sqrt(w / W) Z_free`` and ``sqrt(w / W) (y - Z_fixed theta_fixed)`` over the windowed
    samples, ``Z`` the design at ``theta_free``'s nonlinear values (the exact path's columns);
    ``Z_free`` in the order of the free linear positions ``lin``."""
    layout, model = separable.layout, separable.model
    theta = layout.full(theta_free)
    Z = evaluator.sim.design_stack(theta[model.nonlinear_index][None, :])[0]
    lin_list = model.linear_index.tolist()
    free = layout.free
    cols = [lin_list.index(free[k]) for k in lin]
    fixed = [j for j, i in enumerate(lin_list) if i not in set(free.tolist())]
    y = evaluator.sim.y
    if fixed:
        y = y - Z[:, fixed] @ theta[model.linear_index[fixed]]
    sw = evaluator.sqrt_w
    return Z[:, cols] * sw[:, None], y * sw


def _nonlinear_columns(evaluator, theta_free: np.ndarray, nl: np.ndarray, scaled: _Scaled,
                       lower_nl: np.ndarray) -> np.ndarray:
    """Central differences of the weighted residual in the nonlinear free parameters (native
    units), every shifted point predicted in one call."""
    u = scaled.to_unit(theta_free[nl], lower_nl)
    pts = _stencil(u, PROFILE_STEP)
    batch = np.repeat(theta_free[None, :], pts.shape[0], axis=0)
    batch[:, nl] = scaled.to_native(pts)
    layout = evaluator.layout
    with np.errstate(all="ignore"):
        r = evaluator.sqrt_w * evaluator.sim.residuals(layout.full(batch))
    out = np.empty((r.shape[1], nl.size))
    for i in range(nl.size):
        plus, minus = 1 + 2 * i, 2 + 2 * i
        out[:, i] = (r[plus] - r[minus]) / (batch[plus, nl[i]] - batch[minus, nl[i]])
    return out


def _linear_polish(A: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray):
    """``min |A u - b|`` within ``[lb, ub]`` (``scipy.optimize.lsq_linear``; bounded-variable
    least squares when any bound is finite, else its least-squares solution)."""
    bounded = np.isfinite(lb) | np.isfinite(ub)
    return lsq_linear(A, b, bounds=(lb, ub), method="bvls" if bounded.any() else "trf",
                      tol=1e-14, lsmr_tol=None)


def _numerical_jacobian(objective, theta: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Forward differences of the residual, step ``1e-6 scale`` (native units)."""
    r0 = objective.residual(theta)
    J = np.empty((r0.size, theta.size))
    for j in range(theta.size):  # one column per parameter, not per particle
        step = 1e-6 * scale[j]
        t = theta.copy()
        t[j] += step
        J[:, j] = (objective.residual(t) - r0) / step
    return J


def _lag1(objective, theta_free: np.ndarray) -> float:
    r = objective.residual_from_predictions(theta_free)
    sw = objective.sqrt_w
    num = den = 0.0
    for sl in objective.sim.slices:
        keep = sw[sl] > 0
        e = (r[sl][keep] / sw[sl][keep]) if keep.any() else np.zeros(0)
        if e.size < 3:
            continue
        e = e - e.mean()
        num += float(e[1:] @ e[:-1])
        den += float(e @ e)
    return num / den if den > 0 else 0.0


def uncertainty(objective, theta_free: np.ndarray, jacobian: np.ndarray) -> Uncertainty:
    """Standard errors, correlation and conditioning at ``theta_free`` from ``jacobian``.

    ``jacobian`` is that of the weighted residual ``sqrt(w / W) (prediction - y)`` in native
    units, so ``sum(residual^2)`` is the cost^2 and ``cov = SSE / (n - p) (J'J)^-1`` (any matrix
    with that ``J'J``: a linear objective's ``k``-row factor). For a linear objective SSE and the
    residual's autocorrelation come from its statistics, otherwise from the residual itself.
    """
    J = np.asarray(jacobian, dtype=np.float64)
    p = J.shape[1]
    stats = getattr(objective, "statistics", None)
    if stats is not None:
        # A linear objective: the residual's sum of squares and its autocorrelation follow
        # from the runs' statistics (optim.statistics), without a pass over the samples.
        n = stats.n_weighted
        sse = objective.cost_full(theta_free) ** 2
    else:
        n = int(np.count_nonzero(objective.sim.sample_weights > 0))
        r = objective.residual_from_predictions(theta_free)
        sse = float(r @ r)
    dof = max(n - p, 1)
    norms = np.sqrt(np.sum(J * J, axis=0))
    safe = np.where(norms > 0, norms, 1.0)
    _, s, vt = np.linalg.svd(J / safe, full_matrices=False)
    cond = float(s[0] / s[-1]) if s[-1] > 0 and np.all(norms > 0) else float("inf")
    rho = (objective.lag1_autocorrelation(theta_free) if stats is not None
           else _lag1(objective, theta_free))
    rho = min(rho, 1.0 - 1e-9)
    inflation = (1.0 + rho) / (1.0 - rho) if rho > 0 else 1.0
    scale = (sse / dof) * inflation
    keep = s > s[0] * 1e-12 if s.size and s[0] > 0 else np.zeros(s.size, bool)
    pinv = (vt[keep].T / s[keep] ** 2) @ vt[keep]
    pseudo = pinv / np.outer(safe, safe) * scale
    if np.isfinite(cond) and cond < 1e12:
        inv = (vt.T / s**2) @ vt
        cov = inv / np.outer(safe, safe) * (sse / dof) * inflation
        se = np.sqrt(np.maximum(np.diag(cov), 0.0))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = cov / np.outer(se, se)
        corr = np.clip(np.where(np.isfinite(corr), corr, np.nan), -1.0, 1.0)
        np.fill_diagonal(corr, 1.0)
    else:
        cov = np.full((p, p), np.nan)
        se = np.full(p, np.nan)
        # With a singular Jacobian the correlation of the unscaled normal matrix still shows
        # which coefficients move together.
        G = (J / safe).T @ (J / safe)
        # A parameter the residual does not depend on at all (a zero column: the damping of a
        # lag of vanishing delay) has no correlation with anything: NaN, not a warning.
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = G / np.sqrt(np.outer(np.diag(G), np.diag(G)))
        corr = np.where(np.isfinite(corr), corr, np.nan)
    return Uncertainty(
        std_errors=se,
        covariance=cov,
        correlation=corr,
        condition_number=cond,
        smallest_direction=vt[-1],
        lag1_autocorrelation=float(rho),
        inflation=float(inflation),
        dof=dof,
        pseudo_covariance=pseudo,
    )


def identifiability_warnings(
    names: Sequence[str],
    unc: Uncertainty,
    *,
    pair_notes: Mapping[tuple[str, str], str] | None = None,
    hints: Sequence[tuple[Sequence[str], str]] = (),
) -> list[str]:
    """Plain-language warnings naming the coefficients the data cannot tell apart.

    ``pair_notes`` maps a pair of names (in ``names`` order) to the warning given instead of the
    generic one when that pair is correlated (a pair whose identified combination the caller
    reports). ``hints``: ``((names, why), ...)`` from the
    model (:meth:`model.hitch.HitchModel.conditioning_hints`); the first whose names the weakest
    direction involves says why a fit is ill-conditioned.
    """
    out: list[str] = []
    corr = unc.correlation
    notes = dict(pair_notes or {})
    p = len(names)
    for i in range(p):
        for j in range(i + 1, p):
            c = corr[i, j]
            if (names[i], names[j]) in notes and np.isfinite(c) and abs(c) > CORRELATION_WARN:
                out.append(notes[(names[i], names[j])])
            elif np.isfinite(c) and abs(c) > CORRELATION_WARN:
                out.append(
                    f"{names[i]} and {names[j]} are {'' if c > 0 else 'anti-'}correlated "
                    f"({c:+.4f}): the data determine only a combination of the two, not each on "
                    "its own; their individual values and standard errors are not meaningful"
                )
    if not np.isfinite(unc.condition_number) or unc.condition_number > CONDITION_WARN:
        v = unc.smallest_direction
        order = np.argsort(-np.abs(v))
        weights = np.abs(v) / np.max(np.abs(v))
        involved = [names[k] for k in order if weights[k] > 0.2]
        cond = "infinite" if not np.isfinite(unc.condition_number) else f"{unc.condition_number:.3g}"
        why = next((f" ({text})" for names_, text in hints if set(names_) & set(involved)), "")
        out.append(
            f"ill-conditioned fit (condition number {cond}): the combination of "
            f"{', '.join(involved)} is barely constrained by these runs{why}; fix one of "
            "them or add runs that excite them differently"
        )
    return out
