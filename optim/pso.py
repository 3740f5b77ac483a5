"""Particle swarm minimisation through pyswarms, isolated, reproducible and cancellable.

pyswarms 1.3.0 has three habits a service cannot live with (docs/domain.md, "pyswarms"):

- It configures logging every time it builds an optimiser (adds a console handler and a
  ``report.log`` file handler to the root logger). :func:`quiet_pyswarms` points ``LOG_CFG`` at the
  bundled ``pyswarms_logging.yaml`` (``version: 1, incremental: true``: a no-op) unless the user
  set ``LOG_CFG`` to a file of their own, and restores the root logger's handlers and level and
  every logger's ``disabled`` flag afterwards in any case, so a foreign ``LOG_CFG`` cannot touch the
  host process's logging either.
- It has no seed and draws from the global ``np.random``, so two fits in threads of one process
  would interleave their draws (and anything else in the process drawing from ``np.random``
  would shift them). Choice made here: we drive the swarm ourselves, one iteration at a time,
  with pyswarms' own machinery (``GlobalBestPSO`` holds the swarm; ``compute_pbest``, the
  ``Star`` topology's ``compute_gbest`` and ``compute_position``, its velocity handler and its
  ``intermediate`` boundary handler do the updates) and a private ``RandomState`` per restart
  for every random number the swarm uses: the initial positions and velocities (drawn as
  pyswarms' ``create_swarm`` draws them, handed over as ``init_pos`` and the swarm's velocity)
  and the velocity update (pyswarms' formula ``w v + c1 r1 (pbest - x) + c2 r2 (gbest - x)``
  from ``ops.compute_velocity``, with ``r1``, ``r2`` drawn in the same order). Nothing the
  results depend on comes from the global state, so no lock is held while iterating and fits in
  threads run side by side, whatever else draws from ``np.random`` meanwhile. (Building the
  swarm still makes pyswarms draw an unused velocity from the global state: that happens under a
  lock with the global state saved and restored, so a sequential caller's ``np.random`` stream
  is not advanced.) A restart with seed ``s`` is draw for draw pyswarms' own
  ``GlobalBestPSO.optimize`` after ``np.random.seed(s)``: ``tests/optim/test_pso.py`` checks
  that the cost histories agree exactly.
- All-infinite costs on the first iteration crash it; non-finite costs become :data:`PENALTY_COST`.

The swarm searches a scaled space (:class:`SearchSpace`), never raw units: by default each
dimension's bounds are mapped to ``[-1, 1]`` (:func:`box_space`), so coefficients that differ by
six orders of magnitude move alike. A dimension whose bounds are both positive and more than a
decade apart (:func:`log_scaled`: the lag's damping ratio, 0.1 to 2) is mapped by its logarithm,
so every decade gets the same share of the swarm. A dimension that starts at 0 (the lag's delay,
0 being no lag; K2) is searched linearly, so its bound, the simpler model, stays reachable. For linear coefficients :func:`whitened_space` goes further
and rotates and scales them by the data (the eigenvectors of the weighted normal matrix), so that
the cost's level sets become spheres: a swarm in box coordinates crawls along the narrow valleys
that correlated regressors make (B24 against O_ff with a quasi-static F_zh), a swarm in whitened
coordinates does not. The swarm never sees the least-squares solution, only a change of variables.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from optim.result import FitCancelled

__all__ = [
    "CLERC",
    "LOGGING_CONFIG",
    "PENALTY_COST",
    "SearchSpace",
    "SwarmResult",
    "box_space",
    "log_scaled",
    "minimize",
    "quiet_pyswarms",
    "restart_seeds",
    "whitened_space",
]

LOG_SPAN = 10.0
"""Positive bounds further apart than this ratio are searched in log coordinates."""

CLERC = {"w": 0.7298, "c1": 1.49618, "c2": 1.49618}
"""Clerc and Kennedy's constriction constants, a sound default (docs/domain.md, "pyswarms")."""

PENALTY_COST = 1e30
"""Cost given to particles whose objective is NaN or infinite (large, finite, comparable)."""

LOGGING_CONFIG = Path(__file__).with_name("pyswarms_logging.yaml")

_LOCK = threading.RLock()
"""Guards the global ``np.random`` state, ``LOG_CFG`` and logging configuration while pyswarms
code that touches them runs."""

Objective = Callable[[np.ndarray], np.ndarray]
"""``(n_particles, n_dims)`` parameters in native units -> ``(n_particles,)`` costs."""

IterationCallback = Callable[[int, int, float], "bool | None"]
"""``callback(restart, iteration, best_cost)`` after every iteration; ``True`` cancels."""


def _user_log_cfg() -> str | None:
    value = os.environ.get("LOG_CFG")
    return value if value and Path(value).is_file() else None


@contextmanager
def quiet_pyswarms():
    """Run pyswarms code (import, building an optimiser) without it touching logging.

    Holds the process-wide lock. ``LOG_CFG`` is set to the bundled no-op config unless it already
    names an existing file (the user's choice, respected for pyswarms' own loggers) and is put back
    as it was afterwards; the root logger's handlers and level and all loggers' ``disabled`` flags
    are restored whatever the config did.
    """
    with _LOCK:
        root = logging.getLogger()
        handlers, level = list(root.handlers), root.level
        disabled = {
            name: lg.disabled
            for name, lg in logging.root.manager.loggerDict.items()
            if isinstance(lg, logging.Logger)
        }
        saved_env = os.environ.get("LOG_CFG")
        if _user_log_cfg() is None:
            os.environ["LOG_CFG"] = str(LOGGING_CONFIG)
        try:
            yield
        finally:
            if saved_env is None:
                os.environ.pop("LOG_CFG", None)
            else:
                os.environ["LOG_CFG"] = saved_env
            for h in list(root.handlers):
                if h not in handlers:
                    root.removeHandler(h)
                    h.close()
            for h in handlers:
                if h not in root.handlers:
                    root.addHandler(h)
            root.setLevel(level)
            for name, lg in logging.root.manager.loggerDict.items():
                if isinstance(lg, logging.Logger) and name in disabled:
                    lg.disabled = disabled[name]


with quiet_pyswarms():
    from pyswarms.backend.operators import compute_pbest
    from pyswarms.single.global_best import GlobalBestPSO


@contextmanager
def _global_random_preserved():
    """Under the lock, give the global ``np.random`` state back as it was on entry."""
    # The legacy global state is the point here: it is what pyswarms draws from.
    with _LOCK:
        saved = np.random.get_state()  # noqa: NPY002
        try:
            yield
        finally:
            np.random.set_state(saved)  # noqa: NPY002


def _initial_swarm(rng: np.random.RandomState, n_particles: int, lower: np.ndarray,
                   upper: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions and velocities as a freshly built ``GlobalBestPSO`` draws them after
    ``np.random.seed``: ``generate_swarm`` then ``generate_velocity`` (clamp ``(0, 1)``), twice,
    since its constructor resets twice (``SwarmOptimizer.__init__`` and its own); the second
    draw is the swarm it starts from."""
    size = (n_particles, lower.size)
    for _ in range(2):
        low = np.repeat(lower[np.newaxis, :], n_particles, axis=0)
        high = np.repeat(upper[np.newaxis, :], n_particles, axis=0)
        position = 1.0 * rng.uniform(low=low, high=high, size=size)
        velocity = (1 - 0) * rng.random_sample(size=size) + 0
    return position, velocity


def restart_seeds(seed: int, restarts: int) -> list[int]:
    """Independent 32-bit seeds for ``restarts`` swarms, derived from ``seed``."""
    return [int(s) for s in np.random.SeedSequence(int(seed)).generate_state(int(restarts))]


def log_scaled(lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """Boolean mask of the dimensions searched in log coordinates: both bounds positive and
    ``upper / lower > LOG_SPAN`` (more than a decade)."""
    lower = np.asarray(lower, dtype=np.float64)
    upper = np.asarray(upper, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        return (lower > 0) & (upper > 0) & (upper > LOG_SPAN * lower)


@dataclass(frozen=True)
class SearchSpace:
    """Coordinates the swarm moves in: ``s = origin + basis @ u`` with ``u`` in ``[lower, upper]``,
    and ``x = s`` (``x = exp(s)`` in the dimensions of ``log``).

    Attributes
    ----------
    origin
        ``(n,)`` point at ``u = 0`` (native, or its log where ``log``).
    basis
        ``(n, n)`` displacement per unit of each ``u`` coordinate (columns), in those units.
    lower, upper
        ``(n,)`` bounds of ``u``.
    kind
        ``"box"`` or ``"whitened"``, for reports.
    log
        ``(n,)`` boolean: dimensions searched by their logarithm (never whitened ones).
    """

    origin: np.ndarray
    basis: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    kind: str = "box"
    log: np.ndarray | None = None

    @property
    def log_mask(self) -> np.ndarray:
        return np.zeros(self.origin.size, bool) if self.log is None else np.asarray(self.log, bool)

    def to_native(self, u: np.ndarray) -> np.ndarray:
        """``(P, n)`` native positions of ``(P, n)`` swarm coordinates."""
        x = self.origin + u @ self.basis.T
        log = self.log_mask
        if log.any():
            x[..., log] = np.exp(x[..., log])
        return x

    def to_unit(self, x: np.ndarray) -> np.ndarray:
        """``(P, n)`` swarm coordinates of ``(P, n)`` native positions (the inverse of
        :meth:`to_native`; not clipped to the bounds)."""
        s = np.array(np.atleast_2d(x), dtype=np.float64)
        log = self.log_mask
        if log.any():
            with np.errstate(divide="ignore", invalid="ignore"):
                s[:, log] = np.log(s[:, log])
        return np.linalg.solve(self.basis, (s - self.origin).T).T


def _box_scale(lower: np.ndarray, upper: np.ndarray, log: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Middle and half-width of each dimension's bounds, in log units where ``log``."""
    lo = np.where(log, np.log(np.where(log, lower, 1.0)), lower)
    hi = np.where(log, np.log(np.where(log, upper, 1.0)), upper)
    return 0.5 * (hi + lo), 0.5 * (hi - lo)


def box_space(lower: np.ndarray, upper: np.ndarray, log: np.ndarray | None = None) -> SearchSpace:
    """Each dimension's ``[lower, upper]`` mapped to ``[-1, 1]``, by its logarithm where ``log``
    (default :func:`log_scaled`)."""
    lower = np.asarray(lower, dtype=np.float64).ravel()
    upper = np.asarray(upper, dtype=np.float64).ravel()
    _check_bounds(lower, upper)
    n = lower.size
    log = log_scaled(lower, upper) if log is None else _check_log(log, lower)
    mid, half = _box_scale(lower, upper, log)
    return SearchSpace(mid, np.diag(half), -np.ones(n), np.ones(n), "box", log)


def _check_log(log, lower: np.ndarray) -> np.ndarray:
    log = np.asarray(log, dtype=bool).ravel()
    if log.shape != lower.shape:
        raise ValueError(f"log mask has {log.size} entries for {lower.size} dimensions")
    if np.any(log & ~(lower > 0)):
        raise ValueError("a dimension searched in log coordinates needs a positive lower bound")
    return log


def whitened_space(
    lower: np.ndarray,
    upper: np.ndarray,
    gram: np.ndarray,
    index: np.ndarray | None = None,
    log: np.ndarray | None = None,
    coupling: np.ndarray | None = None,
) -> SearchSpace:
    """Whiten the dimensions ``index`` by the normal matrix ``gram``; box-scale the others (by
    their logarithm where ``log``, default :func:`log_scaled` of the others).

    With ``gram = G`` (``(k, k)``, ``k = len(index)``, of the weighted design in native units of
    those dimensions) the cost's quadratic part is ``d' G d``; with ``G = V L V'`` the coordinates
    ``u = L^(1/2) V' d`` make it ``|u|^2``. ``u``'s bounds are the smallest box that contains the
    image of the ``[lower, upper]`` box, centred on its middle, so the swarm still covers every
    point the box bounds allow.

    Parameters
    ----------
    lower, upper
        ``(n,)`` native bounds (they define the origin and the extent of the search).
    gram
        ``(k, k)`` symmetric positive semi-definite.
    index
        Positions of the whitened dimensions (default all).
    log
        Boolean mask of the box-scaled dimensions searched by their logarithm; whitened ones
        never are (their cost is quadratic in native units).
    coupling
        ``(k, n)``: the normal matrix's block between the whitened dimensions and all
        dimensions (native units; only the columns of box-scaled, not log-scaled dimensions
        are read). With it, moving a box-scaled dimension moves the whitened ones along with it
        by their least-squares response (``-G^-1 g_j`` per unit), so a box-scaled coefficient
        correlated with whitened ones does not make a narrow valley; its own native value still
        moves only with its own coordinate, so its bounds hold exactly.
    """
    lower = np.asarray(lower, dtype=np.float64).ravel()
    upper = np.asarray(upper, dtype=np.float64).ravel()
    _check_bounds(lower, upper)
    n = lower.size
    index = np.arange(n) if index is None else np.asarray(index, dtype=int)
    whitened = np.zeros(n, bool)
    whitened[index] = True
    log = (log_scaled(lower, upper) if log is None else _check_log(log, lower)) & ~whitened
    origin, half = _box_scale(lower, upper, log)
    basis = np.diag(half)
    lo, hi = -np.ones(n), np.ones(n)
    if index.size:
        G = np.asarray(gram, dtype=np.float64)
        # Equilibrate first so the eigen-decomposition does not depend on units.
        d = np.sqrt(np.abs(np.diag(G)))
        d = np.where(d > 0, d, 1.0 / half[index])
        lam, V = np.linalg.eigh(G / np.outer(d, d))
        lam = np.maximum(lam, lam.max() * 1e-14 if lam.max() > 0 else 1.0)
        root = np.sqrt(lam)
        block = (V / root) / d[:, None]          # native displacement per unit u
        extent = np.abs((V * root).T * d) @ half[index]   # |L^(1/2) V' D| @ half
        B = basis.copy()
        B[np.ix_(index, index)] = block
        if coupling is not None:
            C = np.asarray(coupling, dtype=np.float64)
            Ginv = (V / lam) @ V.T / np.outer(d, d)
            for j in np.flatnonzero(~whitened & ~log):
                B[index, j] = -(Ginv @ C[:, j]) * half[j]
        basis = B
        lo[index], hi[index] = -extent, extent
    return SearchSpace(origin, basis, lo, hi, "whitened", log)


def _check_bounds(lower: np.ndarray, upper: np.ndarray) -> None:
    if lower.shape != upper.shape or lower.size == 0:
        raise ValueError("lower and upper must be non-empty and of the same length")
    ok = np.isfinite(lower) & np.isfinite(upper) & (upper > lower)
    if not np.all(ok):
        bad = int(np.flatnonzero(~ok)[0])
        raise ValueError(f"bounds of dimension {bad} are not finite with lower < upper: "
                         f"[{lower[bad]}, {upper[bad]}]")


@dataclass
class SwarmResult:
    """Outcome of :func:`minimize`.

    Attributes
    ----------
    x, cost
        Best position (native units) and its cost over all restarts.
    restart_x, restart_costs
        Best position and cost of each restart.
    history
        ``history[r][i]``: best cost of restart ``r`` after iteration ``i``.
    iterations
        Iterations run by each restart.
    stop_reasons
        ``"stall"``, ``"iterations"`` or ``"time"`` per restart.
    seeds
        Seed of each restart.
    best_restart
        Index of the restart that gave ``x``.
    seeded_restarts
        Indices of the restarts that started from ``seed_points``.
    elapsed_s, objective_s
        Wall time of all restarts and the part spent inside the objective.
    options
        The swarm's settings.
    """

    x: np.ndarray
    cost: float
    restart_x: list[np.ndarray]
    restart_costs: list[float]
    history: list[list[float]]
    iterations: list[int]
    stop_reasons: list[str]
    seeds: list[int]
    best_restart: int
    elapsed_s: float
    objective_s: float
    options: dict[str, Any] = field(default_factory=dict)
    seeded_restarts: list[int] = field(default_factory=list)

    @property
    def spread(self) -> float:
        return float(max(self.restart_costs) - min(self.restart_costs))

    @property
    def unseeded_spread(self) -> float | None:
        """Spread of the restarts that searched from random swarms alone (``None`` with fewer
        than two): what says whether independent searches agree."""
        costs = [c for r, c in enumerate(self.restart_costs) if r not in self.seeded_restarts]
        return float(max(costs) - min(costs)) if len(costs) >= 2 else None


def _velocity(swarm, opt, rng: np.random.RandomState) -> np.ndarray:
    """pyswarms' ``ops.compute_velocity`` with the restart's own generator instead of the global
    one: same formula, same order of draws, then pyswarms' velocity handler."""
    size = swarm.position.shape
    o = swarm.options
    cognitive = o["c1"] * rng.uniform(0, 1, size) * (swarm.pbest_pos - swarm.position)
    social = o["c2"] * rng.uniform(0, 1, size) * (swarm.best_pos - swarm.position)
    temp = o["w"] * swarm.velocity + cognitive + social
    return opt.vh(temp, opt.velocity_clamp, position=swarm.position, bounds=opt.bounds)


def _evaluate(objective: Objective, x: np.ndarray) -> np.ndarray:
    cost = np.asarray(objective(x), dtype=np.float64)
    if cost.shape != (x.shape[0],):
        raise ValueError(
            f"objective returned shape {cost.shape}; expected ({x.shape[0]},), one cost per particle"
        )
    return np.where(np.isfinite(cost), cost, PENALTY_COST)


def minimize(
    objective: Objective,
    lower: np.ndarray,
    upper: np.ndarray,
    *,
    particles: int = 40,
    iterations: int = 200,
    restarts: int = 3,
    seed: int = 0,
    ftol: float = 1e-5,
    stall_iterations: int = 20,
    time_budget_s: float | None = None,
    callback: IterationCallback | None = None,
    options: dict[str, float] | None = None,
    space: SearchSpace | None = None,
    seed_points: np.ndarray | None = None,
) -> SwarmResult:
    """Minimise ``objective`` over the box ``[lower, upper]`` with ``restarts`` global-best swarms.

    Parameters
    ----------
    objective
        Maps ``(particles, n_dims)`` positions in native units to ``(particles,)`` costs, the whole
        swarm in one call. NaN and inf become :data:`PENALTY_COST`.
    lower, upper
        ``(n_dims,)`` bounds, ``lower < upper``.
    particles, iterations, restarts
        Swarm size, iteration budget of each restart, number of independent swarms.
    seed
        Seed the restarts' seeds derive from (:func:`restart_seeds`).
    ftol, stall_iterations
        A restart stops when its best cost improved by no more than ``ftol`` (relative) over the
        last ``stall_iterations`` iterations.
    time_budget_s
        Wall-time budget of the whole call, ``None`` for none. Shared out as the restarts go:
        restart ``r`` may use what is left over the restarts still to run, so a restart that
        stalls early leaves its time to the later ones; each runs at least one iteration.
    callback
        ``callback(restart, iteration, best_cost)`` after every iteration (``iteration`` counts
        from 1); returning ``True`` raises :class:`~optim.result.FitCancelled`.
    options
        ``w``, ``c1``, ``c2``; default :data:`CLERC`.
    space
        The swarm's coordinates; default :func:`box_space` of ``lower``, ``upper``.
    seed_points
        ``(k, n_dims)`` native positions the first restart starts with among its particles (the
        first ``k`` of its random initial swarm are moved there, after the random draws, so the
        rest of the swarm and its stream are unchanged): a point known to be good, e.g. the
        optimum of a model this one contains, so the result cannot end above it. Only the first
        restart: a swarm whose best is a good point from the start gathers around it and can
        stall there (seeded in every restart, ``two-mode`` stalled 34 % above its optimum at the
        ``velocity`` optimum on the reference runs), so the others search unseeded. Points
        outside the box are moved onto it (in swarm coordinates). The seeded restart's stall
        stop counts only from its first improvement on the seeds.

    Returns
    -------
    SwarmResult
    """
    if space is None:
        space = box_space(lower, upper)
    if particles < 2 or iterations < 1 or restarts < 1:
        raise ValueError("need particles >= 2, iterations >= 1, restarts >= 1")
    opts = dict(CLERC if options is None else options)
    n_dims = space.lower.size
    unit = (space.lower.copy(), space.upper.copy())
    seeds = restart_seeds(seed, restarts)
    to_native = space.to_native
    seeded = None
    if seed_points is not None and np.size(seed_points):
        seeded = np.clip(space.to_unit(np.atleast_2d(seed_points))[: int(particles)],
                         unit[0], unit[1])
        if not np.all(np.isfinite(seeded)):
            raise ValueError("seed_points must be finite (and positive where searched by log)")

    objective_s = 0.0
    t_start = time.perf_counter()
    restart_x: list[np.ndarray] = []
    restart_costs: list[float] = []
    history: list[list[float]] = []
    iters_run: list[int] = []
    reasons: list[str] = []
    opt = None
    for r, rseed in enumerate(seeds):
        t_restart = time.perf_counter()
        restart_budget_s = (None if time_budget_s is None else
                            (time_budget_s - (t_restart - t_start)) / (restarts - r))
        rng = np.random.RandomState(rseed)
        position, velocity = _initial_swarm(rng, int(particles), unit[0], unit[1])
        seeding = seeded is not None and r == 0
        if seeding:
            position[: seeded.shape[0]] = seeded
        with _global_random_preserved(), quiet_pyswarms():
            if opt is None:
                opt = GlobalBestPSO(
                    n_particles=int(particles), dimensions=n_dims, options=opts, bounds=unit,
                    bh_strategy="intermediate", init_pos=position,
                )
            else:
                opt.init_pos = position
                opt.reset()
        opt.swarm.velocity = velocity
        swarm = opt.swarm
        opt.bh.memory = swarm.position
        opt.vh.memory = swarm.position
        swarm.pbest_cost = np.full(int(particles), np.inf)
        hist: list[float] = []
        reason = "iterations"
        for i in range(int(iterations)):
            t0 = time.perf_counter()
            swarm.current_cost = _evaluate(objective, to_native(swarm.position))
            objective_s += time.perf_counter() - t0
            swarm.pbest_pos, swarm.pbest_cost = compute_pbest(swarm)
            swarm.best_pos, swarm.best_cost = opt.top.compute_gbest(swarm)
            best = float(swarm.best_cost)
            hist.append(best)
            if callback is not None and callback(r, i + 1, best):
                raise FitCancelled(f"cancelled by the caller at restart {r}, iteration {i + 1}")
            if seeding and i == 0:
                seed_cost = float(np.min(swarm.current_cost[: seeded.shape[0]]))
            # A seeded restart whose best is still the seed has not started to search: its
            # other particles are still on their way, so its stall clock starts when it
            # first improves on the seed.
            moved = not seeding or best < seed_cost
            if moved and len(hist) > stall_iterations:
                past = hist[-1 - stall_iterations]
                if past - best <= ftol * abs(past):
                    reason = "stall"
                    break
            if restart_budget_s is not None and time.perf_counter() - t_restart >= restart_budget_s:
                reason = "time"
                break
            if i + 1 == iterations:
                break
            swarm.velocity = _velocity(swarm, opt, rng)
            swarm.position = opt.top.compute_position(swarm, opt.bounds, opt.bh)
        best_u = swarm.pbest_pos[int(np.argmin(swarm.pbest_cost))].copy()
        restart_x.append(to_native(best_u))
        restart_costs.append(float(np.min(swarm.pbest_cost)))
        history.append(hist)
        iters_run.append(len(hist))
        reasons.append(reason)
    best_restart = int(np.argmin(restart_costs))
    return SwarmResult(
        x=restart_x[best_restart],
        cost=restart_costs[best_restart],
        restart_x=restart_x,
        restart_costs=restart_costs,
        history=history,
        iterations=iters_run,
        stop_reasons=reasons,
        seeds=seeds,
        best_restart=best_restart,
        elapsed_s=time.perf_counter() - t_start,
        objective_s=objective_s,
        options={
            **opts, "bh_strategy": "intermediate", "ftol": ftol,
            "stall_iterations": stall_iterations, "max_iterations": int(iterations),
            "time_budget_s": time_budget_s, "space": space.kind,
            "log_dims": [int(i) for i in np.flatnonzero(space.log_mask)],
            "seed_points": 0 if seeded is None else int(seeded.shape[0]),
        },
        seeded_restarts=[] if seeded is None else [0],
    )
