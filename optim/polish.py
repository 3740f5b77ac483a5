"""Local refinement from the swarm's best, and what the data say about each coefficient.

:func:`polish` runs :func:`scipy.optimize.least_squares` on the weighted residual from the PSO
best (for a linear objective, :func:`scipy.optimize.lsq_linear` on its ``k``-row factor:
Gauss-Newton on a quadratic is exact), in the swarm's scaled coordinates (each free parameter's search bounds mapped to
``[-1, 1]``, by their logarithm for the parameters the swarm searched in log space), so the trust
region treats coefficients of very different magnitudes alike. Linear parameters are unbounded
there (the swarm's box is a search aid, not a constraint); nonlinear ones keep their bounds (they
carry physical limits, e.g. a positive natural frequency).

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
from scipy.optimize import least_squares, lsq_linear

__all__ = [
    "CONDITION_WARN",
    "CORRELATION_WARN",
    "PolishOutcome",
    "Uncertainty",
    "identifiability_warnings",
    "polish",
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
    """

    theta_free: np.ndarray
    cost_rms_N: float
    cost_before_rms_N: float
    accepted: bool
    success: bool
    message: str
    nfev: int
    jacobian: np.ndarray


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
