"""A certificate for the nonlinear search: how far the fit's nonlinear parameters can be trusted.

A fit with free nonlinear parameters (the lag's ``tau`` and ``zeta``, K2) has no exact optimum
to compare with, as linear models have their least-squares oracle. What can be checked cheaply:

- with one or two free nonlinear parameters, a coarse grid over their box, every point with the
  free linear parameters solved exactly there (the separable objective's batched least squares,
  one vectorised call for the whole grid); the certificate says whether any grid point beats the
  fit and by how much. The grid is in the coordinates the swarm searched (logarithmic where
  it searched by the logarithm; quadratically spaced from a bound at 0), endpoints included,
  so the simpler model at a bound (the lag at ``tau = 0``) is one of its points;
- with more, the spread of the swarm's restarts (independent searches from random swarms):
  a small spread is evidence, not proof, that they found one optimum.

Nothing here depends on the model: only on which parameters are nonlinear and their bounds
(``docs/fitting.md``, "The certificate of a nonlinear search").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from optim import pso
from optim.objective import SeparableObjective

__all__ = ["GRID_POINTS", "certificate"]

GRID_POINTS = {1: 61, 2: 25}
"""Grid points per parameter for one and for two free nonlinear parameters (61 and 625 points)."""

BEATEN_NOTE_FRACTION = 1e-9
"""A grid point counts as beating the fit when its cost is lower by more than this fraction."""


def grid_scan(model: Any, sim: Any, layout: Any, lower: np.ndarray, upper: np.ndarray):
    """The coarse grid over the free nonlinear parameters (one or two), each point with the free
    linear parameters solved exactly; ``None`` with none or more than two.

    Returns
    -------
    tuple or None
        ``(grid, costs, log, lo)``: the points ``(m, n_nl)`` in the order of the free nonlinear
        parameters (model order), their costs ``(m,)`` (N, ``inf`` where undefined), which
        dimensions were spaced by the logarithm, and their lower bounds.
    """
    search = np.array([i for i in model.nonlinear_index if i in set(layout.free.tolist())],
                      dtype=int)
    if not 1 <= search.size <= 2:
        return None
    objective = SeparableObjective(model, sim, layout)
    lo, hi = lower[search], upper[search]
    log = pso.log_scaled(lo, hi)
    k = GRID_POINTS[search.size]
    u = np.linspace(0.0, 1.0, k)
    axes = []
    for a, b, lg in zip(lo, hi, log, strict=True):
        if lg:
            axes.append(np.exp(np.log(a) + (np.log(b) - np.log(a)) * u))
        elif a == 0:
            # A box starting at 0 usually has the simpler model there (no delay, no load
            # transfer) and the interesting values close to it: quadratic spacing puts the
            # first steps at 1/576 and 3/576 of the box instead of 1/24.
            axes.append(b * u * u)
        else:
            axes.append(a + (b - a) * u)
    mesh = np.meshgrid(*axes, indexing="ij")
    grid = np.column_stack([m.ravel() for m in mesh])
    with np.errstate(all="ignore"):
        costs = np.asarray(objective(grid), dtype=np.float64)
    return grid, np.where(np.isfinite(costs), costs, np.inf), log, lo


def certificate(s: Any) -> dict[str, Any] | None:
    """The certificate of a solve (:class:`optim.solve.Solved`, whose ``grid`` is
    :func:`grid_scan`'s), or ``None`` when no nonlinear parameter is free (a linear fit's
    certificate is its least-squares oracle).

    Returns
    -------
    dict
        ``kind``: ``"grid"`` or ``"restarts"``; ``parameters``: the nonlinear ones searched;
        ``statement``: what it shows, in words. For a grid also ``points`` per parameter,
        ``n_points``, ``best_cost_rms_N`` and ``best_at`` (the best grid point), ``cost_rms_N``
        (the fit's), ``beaten_by_N`` (how much the best grid point is below the fit, 0 when
        none is) and ``beaten``. For restarts ``restart_costs`` and ``spread_cost_rms_N``.
    """
    model, layout = s.model, s.layout
    names = model.param_names
    search = np.array([i for i in model.nonlinear_index if i in set(layout.free.tolist())],
                      dtype=int)
    if search.size == 0:
        return None
    searched = [names[i] for i in search]
    if search.size > 2:
        sw = s.swarm
        costs = [float(c) for c in sw.restart_costs]
        spread = sw.spread
        seeded = (" (the first started from the optimum of a model this one contains)"
                  if sw.seeded_restarts else "")
        statement = (
            f"{len(searched)} nonlinear parameters ({', '.join(searched)}): too many for a grid; "
            + (f"the {len(costs)} restarts{seeded} ended within {spread:.4g} N of each other "
               f"({spread / max(sw.cost, 1e-300) * 100:.3g} % of the best cost)"
               if len(costs) > 1 else "a single restart: nothing to compare it with")
        )
        return {"kind": "restarts", "parameters": searched, "restart_costs": costs,
                "spread_cost_rms_N": spread, "seeded_restarts": list(sw.seeded_restarts),
                "statement": statement}
    grid, costs, log, lo = s.grid
    k = GRID_POINTS[search.size]
    j = int(np.argmin(costs))
    best = float(costs[j])
    fit_cost = float(s.cost_rms_N)
    beaten_by = max(0.0, fit_cost - best)
    beaten = beaten_by > BEATEN_NOTE_FRACTION * fit_cost
    at = {names[i]: float(grid[j, n]) for n, i in enumerate(search)}
    grid_words = " x ".join(f"{k} {n}{' (log)' if lg else ' (quadratic from 0)' if a == 0 else ''}"
                            for n, lg, a in zip(searched, log, lo, strict=True))
    if s.from_grid:
        statement = ("the swarm had missed a better region: the grid's best point ("
                     + ", ".join(f"{n} = {v:.4g}" for n, v in at.items())
                     + f", {best:.6g} N) was lower than the search's result, so the fit was "
                       f"refined from it; no grid point beats the fit now (the best is "
                       f"{best - fit_cost:.4g} N above it)")
    elif beaten:
        statement = (f"a grid point beats the fit by {beaten_by:.4g} N "
                     f"({beaten_by / fit_cost * 100:.3g} %) at "
                     + ", ".join(f"{n} = {v:.4g}" for n, v in at.items())
                     + ": the search missed a better region; more particles or restarts, or "
                       "bounds around that point, may find it")
    else:
        statement = (f"no point of a {grid_words} grid over the search box (linear parameters "
                     f"solved exactly at each) beats the fit: the best is {best - fit_cost:.4g} N "
                     "above it")
    return {"kind": "grid", "parameters": searched, "points": [k] * len(searched),
            "n_points": int(grid.shape[0]), "best_cost_rms_N": best, "best_at": at,
            "cost_rms_N": fit_cost, "beaten_by_N": beaten_by, "beaten": bool(beaten),
            "refined_from_grid": bool(s.from_grid), "statement": statement}
