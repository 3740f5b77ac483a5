"""The least-squares optimum of models linear in their (free) coefficients.

Given recorded inputs, ``legacy``, ``velocity`` and ``two-mode`` with a fixed blend are linear in
their coefficients, so weighted linear least squares gives the exact minimum of the load-case
objective. It is reported beside the PSO result, and the gap between them shows whether the swarm
found the optimum.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
        Numerical rank of the (column-scaled) design; below the number of free parameters the
        optimum is not unique and ``theta`` is the minimum-norm one in scaled coordinates.
    singular_values
        Of the column-scaled weighted design, descending.
    """

    theta_free: np.ndarray
    theta: np.ndarray
    cost_rms_N: float
    rank: int
    singular_values: np.ndarray

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else float("inf")


def least_squares_optimum(objective: LinearObjective) -> OracleResult:
    """Solve the weighted linear least-squares problem of ``objective`` exactly (SVD).

    Columns are scaled to unit norm first, so the rank decision does not depend on units.
    """
    A = objective.design_weighted
    t = objective.target_weighted
    norms = np.sqrt(np.sum(A * A, axis=0))
    norms = np.where(norms > 0, norms, 1.0)
    z, _, rank, sv = np.linalg.lstsq(A / norms, t, rcond=None)
    theta_free = z / norms
    return OracleResult(
        theta_free=theta_free,
        theta=objective.layout.full(theta_free),
        cost_rms_N=objective.cost_full(theta_free),
        rank=int(rank),
        singular_values=sv,
    )


def oracle_gap_pct(cost_rms_N: float, oracle_cost_rms_N: float) -> float:
    """``(cost - oracle) / oracle x 100``: how far above the optimum a cost is (>= 0 up to rounding)."""
    if oracle_cost_rms_N > 0:
        return float((cost_rms_N - oracle_cost_rms_N) / oracle_cost_rms_N * 100.0)
    return 0.0 if cost_rms_N == oracle_cost_rms_N else float("inf")
