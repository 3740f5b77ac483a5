"""The least-squares optimum of models linear in their (free) coefficients.

Given recorded inputs, ``legacy``, ``velocity`` and ``two-mode`` with a fixed blend are linear in
their coefficients, so weighted linear least squares gives the exact minimum of the load-case
objective. It is reported beside the PSO result, and the gap between them shows whether the swarm
found the optimum.

The oracle must be the minimum, also when the design is nearly collinear (a quasi-static F_zh
makes ``B24 F_zh`` almost the offset column; condition numbers of 1e13 happen). A plain
``lstsq(..., rcond=None)`` drops every singular direction below ``eps max(n, k)`` of the largest:
on a few thousand samples that is ~1e-12, so at a condition number of 1e13 a direction the data
do determine (fitting it lowers the residual far more than rounding can explain) is thrown away,
and the "optimum" ends up above what the polish reaches. Here the weighted design is decomposed
once (SVD, columns scaled to unit norm; of its ``k``-row triangular factor from the runs'
statistics, :mod:`optim.statistics`, which has the same singular values); every truncation between that default rank and the
count of singular values above ``eps`` of the largest is solved (with one step of iterative
refinement), each candidate's cost is recomputed from the full residual, and the lowest wins.
A larger rank is taken only when it lowers the cost by more than the typical rounding of that
cost (the bound :meth:`optim.objective.LinearObjective.cost_rounding_N` over the square root of
the number of samples), so a direction that is pure rounding noise (an exactly zero regressor) is
still dropped and the minimum-norm solution kept.

With bounds the user gave, the optimum is that of the bounded problem (the swarm and the polish
are held to the same bounds), so the gap is always measured against the optimum of the problem
actually solved.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import lsq_linear

from optim.objective import LinearObjective

__all__ = ["OracleResult", "least_squares_optimum", "oracle_gap_pct"]


@dataclass(frozen=True)
class OracleResult:
    """The weighted least-squares optimum.

    Attributes
    ----------
    theta_free
        Free coefficients at the optimum (layout order).
    theta
        All coefficients (fixed ones in place), model order.
    cost_rms_N
        The objective there, from the full residual.
    rank
        Singular directions of the (column-scaled) design used; below the number of free
        parameters the optimum is not unique and ``theta`` is the minimum-norm one in scaled
        coordinates among those directions.
    singular_values
        Of the column-scaled weighted design, descending.
    rounding_rms_N
        Bound on the rounding error of ``cost_rms_N`` (large coefficients of a nearly collinear
        design cancel in the residual): costs closer to it than this are equal.
    """

    theta_free: np.ndarray
    theta: np.ndarray
    cost_rms_N: float
    rank: int
    singular_values: np.ndarray
    rounding_rms_N: float = 0.0

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def least_squares_optimum(objective: LinearObjective, *, lower: np.ndarray | None = None,
                          upper: np.ndarray | None = None) -> OracleResult:
    """Solve the weighted linear least-squares problem of ``objective`` (SVD, see the module
    docstring for the choice of rank), within ``[lower, upper]`` when given.

    Columns are scaled to unit norm first, so the rank decision does not depend on units.

    Parameters
    ----------
    objective
        The linear objective.
    lower, upper
        ``(n_free,)`` bounds on the free coefficients (``-inf``/``inf`` for none): the user's
        bounds, which bind the swarm and the polish too, so the optimum reported is that of the
        same problem. When the unconstrained optimum violates them, the bounded least-squares
        problem is solved by :func:`scipy.optimize.lsq_linear` (bounded-variable least squares).
    """
    free = _unbounded_optimum(objective)
    n = objective.reduced_design.shape[1]
    lo = np.full(n, -np.inf) if lower is None else np.asarray(lower, dtype=np.float64)
    hi = np.full(n, np.inf) if upper is None else np.asarray(upper, dtype=np.float64)
    if np.all(free.theta_free >= lo) and np.all(free.theta_free <= hi):
        return free
    return _bounded_optimum(objective, lo, hi, free.singular_values)


def _bounded_optimum(objective: LinearObjective, lo: np.ndarray, hi: np.ndarray,
                     singular_values: np.ndarray) -> OracleResult:
    # The k-row factor has the design's normal matrix and the same minimiser.
    A = objective.reduced_design
    t = objective.reduced_target
    norms = np.sqrt(np.sum(A * A, axis=0))
    norms = np.where(norms > 0, norms, 1.0)
    # The bounds scale with the columns: x_scaled = x * norm.
    res = lsq_linear(A / norms, t, bounds=(lo * norms, hi * norms), method="bvls",
                     tol=1e-14)
    theta_free = np.clip(res.x / norms, lo, hi)
    return OracleResult(
        theta_free=theta_free,
        theta=objective.layout.full(theta_free),
        cost_rms_N=float(objective.cost_full(theta_free)),
        rank=int(np.count_nonzero(singular_values > 0)),
        singular_values=singular_values,
        rounding_rms_N=float(objective.cost_rounding_N(theta_free)),
    )


def _unbounded_optimum(objective: LinearObjective) -> OracleResult:
    # On the k-row factor R of the weighted design (R'R = A'A, R'r = A't): its singular values
    # and right-singular vectors are the design's, so the rank decision and the solution are
    # those of the samples' SVD at the cost of a k x k one.
    A = objective.reduced_design
    t = objective.reduced_target
    n_rows = max(objective.n_samples, A.shape[0])
    norms = np.sqrt(np.sum(A * A, axis=0))
    norms = np.where(norms > 0, norms, 1.0)
    As = A / norms
    U, s, Vt = np.linalg.svd(As, full_matrices=False)
    eps = np.finfo(np.float64).eps
    s_max = s[0] if s.size and s[0] > 0 else 0.0
    lowest = int(np.count_nonzero(s > s_max * eps * max(n_rows, As.shape[1])))
    highest = int(np.count_nonzero(s > s_max * eps))

    def solve(k: int) -> np.ndarray:
        if k == 0:
            return np.zeros(As.shape[1])
        V, Uk, sk = Vt[:k].T, U[:, :k], s[:k]
        z = V @ ((Uk.T @ t) / sk)
        # One step of iterative refinement: the residual of the first solve carries what
        # rounding left out along the kept directions.
        z = z + V @ ((Uk.T @ (t - As @ z)) / sk)
        return z

    # The rounding bound is a worst case; the errors of the n residual samples are independent,
    # so the cost (their 2-norm) is typically off by the bound over sqrt(n): a direction that
    # lowers the cost by more than that is real.
    typical = 1.0 / np.sqrt(max(n_rows, 1))
    best = None
    for k in range(lowest, highest + 1):
        theta_free = solve(k) / norms
        cost = objective.cost_full(theta_free)
        rounding = objective.cost_rounding_N(theta_free)
        if not np.isfinite(cost):
            continue
        if best is None or cost < best[1] - typical * (rounding + best[2]):
            best = (theta_free, cost, rounding, k)
    if best is None:  # every candidate non-finite: report the minimum-norm default
        theta_free = solve(lowest) / norms
        best = (theta_free, objective.cost_full(theta_free), float("inf"), lowest)
    theta_free, cost, rounding, rank = best
    return OracleResult(
        theta_free=theta_free,
        theta=objective.layout.full(theta_free),
        cost_rms_N=float(cost),
        rank=int(rank),
        singular_values=s,
        rounding_rms_N=float(rounding),
    )


def oracle_gap_pct(cost_rms_N: float, oracle_cost_rms_N: float) -> float:
    """``(cost - oracle) / oracle x 100``: how far above the optimum a cost is (>= 0 up to rounding)."""
    if oracle_cost_rms_N > 0:
        return float((cost_rms_N - oracle_cost_rms_N) / oracle_cost_rms_N * 100.0)
    return 0.0 if cost_rms_N == oracle_cost_rms_N else float("inf")
