"""The load-case objective: weighted RMS of the F_xh residual over all samples of a load case.

``cost = sqrt( sum_r w_r sum_i e_ri^2 / sum_r w_r n_r )`` over the windowed samples (the
definition of :class:`model.simulate.LoadCaseSimulator`, which every evaluator here is built on).
Three evaluators of that cost, one per kind of search:

:class:`LinearObjective`
    Every free parameter enters linearly (``legacy``, ``velocity``, ``two-mode`` with its fixed
    blend, or any model with its nonlinear parameters fixed). The mean-square residual of a
    coefficient vector follows exactly from sufficient statistics computed once per load case,
    ``G = X'WX / W``, ``b = X'Wy / W``, ``c = y'Wy / W``::

        cost(theta)^2 = c - 2 theta.b + theta' G theta

    so a swarm costs O(particles x params^2) whatever the number of samples.
:class:`SimulatorObjective`
    Any model: the simulator predicts every run for the whole swarm (``residual_rms``).
:class:`SeparableObjective`
    Models with nonlinear parameters: the swarm searches only the nonlinear ones; for each
    particle the free linear ones are the weighted least-squares solution there (batched over the
    swarm from the simulator's per-particle normal equations), so a particle's cost is the best
    cost reachable with its nonlinear values.

All share a :class:`ParameterLayout` (which parameters are free, which fixed). Costs are in N.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from model.hitch import HitchModel
from model.run import Run
from model.simulate import LoadCaseSimulator
from optim.statistics import LinearStatistics, statistics_of_simulator

__all__ = [
    "DEFAULT_NONLINEAR_METHOD",
    "LinearObjective",
    "ParameterLayout",
    "SeparableObjective",
    "SimulatorObjective",
    "build_simulator",
    "make_objective",
]

DEFAULT_NONLINEAR_METHOD = "separable"
"""How ``method="auto"`` searches models with free nonlinear parameters; chosen by
``bench/bench_fit.py``, where the separable search reached lower costs than the full one with the
same budget on every load case (see its printed table)."""


def build_simulator(
    model: HitchModel,
    runs: Sequence[Run],
    *,
    window_s: tuple[float | None, float | None] | None = None,
    weights: Mapping[str, float] | None = None,
) -> LoadCaseSimulator:
    """The simulator of ``runs`` with only the weights that name them."""
    names = {r.name for r in runs}
    w = {k: v for k, v in dict(weights or {}).items() if k in names}
    return LoadCaseSimulator(model, runs, window_s=window_s, weights=w or None)


_RCOND = 1e-12
"""Relative eigenvalue of an equilibrated normal matrix below which its direction is null."""


class ParameterLayout:
    """Which of a model's parameters are searched and which are held fixed.

    Attributes
    ----------
    names
        All parameter names, model order.
    free
        Positions of the free parameters.
    fixed_values
        ``(n_params,)`` with the fixed values in place (free slots 0).
    """

    def __init__(self, names: Sequence[str], free: np.ndarray, fixed_values: np.ndarray):
        self.names = tuple(names)
        self.free = np.asarray(free, dtype=int)
        self.fixed_values = np.asarray(fixed_values, dtype=np.float64)

    @classmethod
    def build(cls, model: HitchModel, fixed: Mapping[str, float] | None = None) -> ParameterLayout:
        """Layout for ``model`` with ``fixed`` (name -> value); unknown names raise ``KeyError``."""
        fixed = dict(fixed or {})
        names = model.param_names
        unknown = sorted(set(fixed) - set(names))
        if unknown:
            raise KeyError(
                f"unknown parameter(s) {', '.join(unknown)} of model {model.name!r}; "
                f"its parameters: {', '.join(names)}"
            )
        values = np.zeros(len(names))
        for k, v in fixed.items():
            values[names.index(k)] = float(v)
        free = np.array([i for i, n in enumerate(names) if n not in fixed], dtype=int)
        return cls(names, free, values)

    @property
    def free_names(self) -> tuple[str, ...]:
        return tuple(self.names[i] for i in self.free)

    def full(self, theta_free: np.ndarray) -> np.ndarray:
        """``(P, n_params)`` (or ``(n_params,)``) from free values ``(P, n_free)`` (or ``(n_free,)``)."""
        theta_free = np.asarray(theta_free, dtype=np.float64)
        out = np.broadcast_to(self.fixed_values, theta_free.shape[:-1] + (len(self.names),)).copy()
        out[..., self.free] = theta_free
        return out


class _Base:
    """What all evaluators share: the simulator, the layout, full-residual evaluation."""

    mode = ""

    def __init__(self, model: HitchModel, sim: LoadCaseSimulator, layout: ParameterLayout):
        self.model, self.sim, self.layout = model, sim, layout
        self.sqrt_w = np.sqrt(sim.sample_weights / sim.weight_sum)
        """``sqrt(w / W)`` per windowed sample: weighted residuals' sum of squares is the cost^2."""

    @property
    def n_free(self) -> int:
        return int(self.layout.free.size)

    def predict_runs(self, theta: np.ndarray) -> list[np.ndarray]:
        """Per run, the prediction of the full vector ``theta`` ``(n_params,)`` on its windowed
        samples."""
        preds = self.sim.predict(np.asarray(theta, dtype=np.float64)[None, :])
        return [p[0][m] for p, m in zip(preds, self.sim.masks, strict=True)]

    def residual_from_predictions(self, theta_free: np.ndarray) -> np.ndarray:
        """Weighted residual ``sqrt(w / W) (prediction - y)`` of one free vector through the
        simulator's predictions (no shortcuts): its sum of squares is the cost^2."""
        theta = self.layout.full(np.asarray(theta_free, dtype=np.float64))
        return self.sqrt_w * self.sim.residuals(theta[None, :])[0]

    def residual(self, theta_free: np.ndarray) -> np.ndarray:
        """Weighted residual of one free vector (what the polish minimises)."""
        return self.residual_from_predictions(theta_free)

    def jacobian(self, theta_free: np.ndarray) -> np.ndarray | None:
        """Jacobian of :meth:`residual` in native units, or ``None`` where it is estimated
        numerically."""
        return None

    def polish_residual(self, theta_free: np.ndarray) -> np.ndarray:
        """What the polish minimises: a residual whose sum of squares is the cost^2 up to a
        constant (by default :meth:`residual` itself)."""
        return self.residual(theta_free)

    def polish_jacobian(self, theta_free: np.ndarray) -> np.ndarray | None:
        """Jacobian of :meth:`polish_residual` (``J'J`` is that of the full residual), or ``None``."""
        return self.jacobian(theta_free)

    def cost_full(self, theta_free: np.ndarray) -> float:
        """The cost (N) of one free vector recomputed from the full residual."""
        r = self.residual_from_predictions(theta_free)
        return float(np.sqrt(r @ r))


class SimulatorObjective(_Base):
    """Cost of the whole swarm by predicting every run (any model), one vectorised call."""

    mode = "simulator"

    def linear_gram(self, theta_nl: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Positions (in the free vector) of the free linear parameters and their normal matrix
        ``X' W X / W`` at the nonlinear values ``theta_nl`` (for whitening the search)."""
        free = self.layout.free.tolist()
        lin = self.model.linear_index.tolist()
        pos = np.array([k for k, i in enumerate(free) if i in lin], dtype=int)
        cols = [lin.index(free[k]) for k in pos]
        ne = self.sim.normal_equations(np.atleast_2d(theta_nl))
        G = ne.gram[0] / ne.weight_sum
        return pos, G[np.ix_(cols, cols)]

    def __call__(self, theta_free: np.ndarray) -> np.ndarray:
        theta = self.layout.full(np.atleast_2d(theta_free))
        with np.errstate(all="ignore"):
            try:
                return self.sim.residual_rms(theta)
            except ValueError:
                # Some particles outside the model's domain (e.g. a lag's wn <= 0): score the
                # valid ones together, penalise the rest.
                return self._masked(theta)

    def _masked(self, theta: np.ndarray) -> np.ndarray:
        lo, hi = self.model.nonlinear_bounds(self.sim.runs)
        nl = theta[:, self.model.nonlinear_index]
        ok = np.all((nl >= lo) & (nl <= hi), axis=1)
        out = np.full(theta.shape[0], np.inf)
        if ok.any():
            out[ok] = self.sim.residual_rms(theta[ok])
        return out


class LinearObjective(_Base):
    """Exact cost from sufficient statistics, for layouts whose free parameters are all linear.

    Nonlinear parameters, if the model has any, must be fixed: the design is built at their fixed
    values. Everything is computed from the per-run statistics of :mod:`optim.statistics` (the
    triangular factor of each run's ``[X | y]``), never from the samples again: the swarm's cost,
    :meth:`cost_full`, the polish's ``k``-row residual, the rounding bound, and through them the
    oracle and the standard errors. Columns are scaled to unit norm before the quadratic form is
    formed, so it is well conditioned whatever the units.

    Parameters
    ----------
    model, sim, layout
        The model, its simulator of the load case (``None`` when ``statistics`` are given) and
        the layout.
    statistics
        The runs' :class:`optim.statistics.LinearStatistics` (weights applied); by default built
        from ``sim`` (one pass over its samples).

    Raises
    ------
    ValueError
        A free nonlinear parameter.
    """

    mode = "sufficient-statistics"

    def __init__(self, model: HitchModel, sim: LoadCaseSimulator | None, layout: ParameterLayout,
                 statistics: LinearStatistics | None = None):
        self.model, self.sim, self.layout = model, sim, layout
        if sim is not None:
            self.sqrt_w = np.sqrt(sim.sample_weights / sim.weight_sum)
        lin, nl = model.linear_index, model.nonlinear_index
        free = set(layout.free.tolist())
        free_nl = sorted(free & set(nl.tolist()))
        if free_nl:
            raise ValueError(
                "sufficient statistics need every free parameter linear; free nonlinear: "
                + ", ".join(layout.names[i] for i in free_nl)
            )
        if statistics is None:
            if sim is None:
                raise ValueError("a linear objective needs a simulator or statistics")
            statistics = statistics_of_simulator(
                sim, layout.fixed_values[nl][None, :] if nl.size else None)
        self.statistics = statistics
        lin_list = lin.tolist()
        self._free_cols = [lin_list.index(i) for i in layout.free]
        self._fixed_cols = [j for j, i in enumerate(lin_list) if i not in free]
        self._theta_fixed = layout.fixed_values[lin[self._fixed_cols]]
        F = statistics.factor
        target = F[:, -1] - F[:, self._fixed_cols] @ self._theta_fixed
        # One factor of the free columns and the target net of the fixed terms:
        # cost^2 = |R theta - r|^2 + rest^2.
        reduced = np.linalg.qr(np.column_stack([F[:, self._free_cols], target]), mode="r")
        k = len(self._free_cols)
        full = np.zeros((k + 1, k + 1))
        full[: reduced.shape[0]] = reduced
        self._R = full[:k, :k]
        self._qt = full[:k, k]
        self.rest_sq = float(full[k, k] ** 2)
        """The part of the cost^2 no coefficient explains (the target off the design's span)."""
        scale = np.sqrt(np.sum(self._R * self._R, axis=0))
        self.column_scale = np.where(scale > 0, scale, 1.0)
        Rs = self._R / self.column_scale
        self.G = Rs.T @ Rs
        self.b = Rs.T @ self._qt
        self.c = float(self._qt @ self._qt) + self.rest_sq
        self._n_terms = len(lin_list) + 1

    @property
    def n_samples(self) -> int:
        """Windowed samples of the runs."""
        return self.statistics.n_samples

    @property
    def reduced_design(self) -> np.ndarray:
        """``(k, k)`` triangular ``R`` with ``R'R = A'A`` (``A = sqrt(w / W) X_free``): the
        design on ``k`` rows."""
        return self._R

    @property
    def reduced_target(self) -> np.ndarray:
        """``(k,)`` target on those rows: ``|A theta - t|^2 = |R theta - r|^2 + rest_sq``."""
        return self._qt

    def linear_theta(self, theta_free: np.ndarray) -> np.ndarray:
        """All linear coefficients (design-column order) from the free ones."""
        out = np.empty(len(self._free_cols) + len(self._fixed_cols))
        out[self._free_cols] = theta_free
        out[self._fixed_cols] = self._theta_fixed
        return out

    def cost_rounding_N(self, theta_free: np.ndarray) -> float:
        """Bound on the rounding error of the cost computed from the samples at ``theta_free`` (N).

        Each residual sample is a dot product of ``k + 1`` terms, so its computed value is off
        by at most ``(k + 1) eps sum |terms|`` (Higham's bound); the cost, a 2-norm of those
        samples, by at most the 2-norm of the bounds, here from the runs' ``|Z|'|Z|``.
        Negligible for a well-posed fit, but with a nearly collinear design the least-squares
        coefficients are huge and cancel, and two costs closer than this are the same cost.
        """
        u = np.append(np.abs(self.linear_theta(np.asarray(theta_free, dtype=np.float64))), 1.0)
        bound_sq = max(self.statistics.abs_quadratic(u), 0.0)
        return float((self._n_terms + 1) * np.finfo(np.float64).eps * np.sqrt(bound_sq))

    @property
    def gram(self) -> np.ndarray:
        """``X_free' W X_free / W`` in native units (for whitening the search)."""
        return self.G * np.outer(self.column_scale, self.column_scale)

    def __call__(self, theta_free: np.ndarray) -> np.ndarray:
        z = np.atleast_2d(theta_free) * self.column_scale
        ms = self.c - 2.0 * z @ self.b + np.einsum("pk,pk->p", z @ self.G, z)
        return np.sqrt(np.maximum(ms, 0.0))

    def cost_full(self, theta_free: np.ndarray) -> float:
        """The cost (N) of one free vector from the factor, ``sqrt(|R theta - r|^2 + rest_sq)``:
        the residual's 2-norm without the cancellation of the quadratic form."""
        r = self.polish_residual(theta_free)
        return float(np.sqrt(r @ r + self.rest_sq))

    def lag1_autocorrelation(self, theta_free: np.ndarray) -> float:
        """The residual's lag-1 autocorrelation (:meth:`LinearStatistics.lag1_autocorrelation`)."""
        return self.statistics.lag1_autocorrelation(
            self.linear_theta(np.asarray(theta_free, dtype=np.float64)))

    def _sample_view(self) -> tuple[np.ndarray, np.ndarray]:
        if self.sim is None:
            raise ValueError("this objective was built from statistics: it has no samples")
        nl = self.model.nonlinear_index
        X = self.sim.design_stack(self.layout.fixed_values[nl][None, :] if nl.size else None)
        X = X[0] if X.ndim == 3 else X
        y = self.sim.y - X[:, self._fixed_cols] @ self._theta_fixed
        return X[:, self._free_cols] * self.sqrt_w[:, None], y * self.sqrt_w

    @property
    def design_weighted(self) -> np.ndarray:
        """``sqrt(w / W) X_free`` over the samples (built on demand, for checks against the
        samples; needs the simulator)."""
        return self._sample_view()[0]

    @property
    def target_weighted(self) -> np.ndarray:
        """``sqrt(w / W) (y - X_fixed theta_fixed)`` over the samples (as :attr:`design_weighted`)."""
        return self._sample_view()[1]

    def residual(self, theta_free: np.ndarray) -> np.ndarray:
        A, t = self._sample_view()
        return A @ np.asarray(theta_free, dtype=np.float64) - t

    def residual_from_predictions(self, theta_free: np.ndarray) -> np.ndarray:
        if self.sim is None:
            raise ValueError("this objective was built from statistics: it has no samples")
        return super().residual_from_predictions(theta_free)

    def predict_runs(self, theta: np.ndarray) -> list[np.ndarray]:
        if self.sim is None:
            raise ValueError("this objective was built from statistics: it has no samples")
        return super().predict_runs(theta)

    def jacobian(self, theta_free: np.ndarray) -> np.ndarray | None:
        return self.design_weighted if self.sim is not None else self._R

    def polish_residual(self, theta_free: np.ndarray) -> np.ndarray:
        return self._R @ np.asarray(theta_free, dtype=np.float64) - self._qt

    def polish_jacobian(self, theta_free: np.ndarray) -> np.ndarray | None:
        return self._R


class SeparableObjective(_Base):
    """PSO over the free nonlinear parameters; the free linear ones solved per particle.

    ``__call__`` takes ``(P, n_free_nonlinear)`` (in :attr:`search_index` order) and returns per
    particle the least cost over the free linear parameters; :meth:`assemble` gives the whole free
    vector.
    """

    mode = "separable"

    def __init__(self, model: HitchModel, sim: LoadCaseSimulator, layout: ParameterLayout):
        super().__init__(model, sim, layout)
        free = set(layout.free.tolist())
        self.nl = model.nonlinear_index
        self.lin = model.linear_index
        self.search_index = np.array([i for i in self.nl if i in free], dtype=int)
        """Positions (model order) of the parameters the swarm searches."""
        if self.search_index.size == 0:
            raise ValueError("the separable objective needs a free nonlinear parameter")
        lin_list = self.lin.tolist()
        self._a = np.array([j for j, i in enumerate(lin_list) if i in free], dtype=int)
        self._f = np.array([j for j, i in enumerate(lin_list) if i not in free], dtype=int)
        self._theta_f = layout.fixed_values[self.lin[self._f]] if self._f.size else np.zeros(0)
        self._nl_pos = [self.nl.tolist().index(i) for i in self.search_index]

    def _theta_nl(self, x: np.ndarray) -> np.ndarray:
        out = np.broadcast_to(self.layout.fixed_values[self.nl], (x.shape[0], self.nl.size)).copy()
        out[:, self._nl_pos] = x
        return out

    def _reduced(self, x: np.ndarray):
        """Per particle ``(G_aa, b_a, c)`` of the free linear part, normalised by ``W``."""
        ne = self.sim.normal_equations(self._theta_nl(x))
        W = ne.weight_sum
        G, m = ne.gram / W, ne.moment / W
        a, f = self._a, self._f
        Gaa = G[:, a][:, :, a]
        ba = m[:, a]
        c = np.full(G.shape[0], ne.yy / W)
        if f.size:
            tf = self._theta_f
            ba = ba - np.einsum("pij,j->pi", G[:, a][:, :, f], tf)
            c = c - 2.0 * m[:, f] @ tf + np.einsum("i,pij,j->p", tf, G[:, f][:, :, f], tf)
        return Gaa, ba, c

    @staticmethod
    def _solve(G: np.ndarray, b: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per particle the least-squares solution and its mean-square residual.

        The normal matrix is equilibrated and pseudo-inverted with eigenvalues below
        ``_RCOND`` of the largest treated as null (they are rounding noise: the normal matrix
        squares the design's condition number). The mean square is the quadratic form evaluated
        at that solution, ``c - 2 theta.b + theta' G theta``: the cost of an actual coefficient
        vector, never the shortcut ``c - theta.b``, which is only exact at an exact solution and
        can fall below the true minimum when the design is nearly rank-deficient.
        """
        d = np.sqrt(np.abs(np.einsum("pii->pi", G)))
        ok = (np.all(np.isfinite(G), axis=(1, 2)) & np.all(np.isfinite(b), axis=1)
              & np.isfinite(c))
        d = np.where(np.isfinite(d) & (d > 0), d, 1.0)
        Gs = np.where(ok[:, None, None], G / (d[:, :, None] * d[:, None, :]), np.eye(G.shape[1]))
        bs = np.where(ok[:, None], b / d, 0.0)
        # The pseudo-inverse applied to b from one eigendecomposition, without forming it.
        lam, U = np.linalg.eigh(Gs)
        size = np.abs(lam)
        keep = size > _RCOND * size.max(axis=1, keepdims=True)
        inv = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
        z = np.einsum("pij,pj->pi", U, inv * np.einsum("pji,pj->pi", U, bs))
        ms = c - 2.0 * np.einsum("pi,pi->p", z, bs) + np.einsum("pi,pij,pj->p", z, Gs, z)
        z[~ok] = np.nan
        ms[~ok] = np.nan
        return z / d, np.maximum(ms, 0.0)

    def solve_linear(self, x: np.ndarray) -> np.ndarray:
        """``(P, n_free_linear)``: the least-squares linear values at each particle's nonlinear ones."""
        G, b, c = self._reduced(np.atleast_2d(x))
        return self._solve(G, b, c)[0]

    def __call__(self, x: np.ndarray) -> np.ndarray:
        with np.errstate(all="ignore"):
            G, b, c = self._reduced(np.atleast_2d(x))
            _, ms = self._solve(G, b, c)
        return np.sqrt(ms)

    def assemble(self, x: np.ndarray) -> np.ndarray:
        """Free vectors (layout order) from the nonlinear values ``x`` and their linear solution."""
        x = np.atleast_2d(x)
        full = np.zeros((x.shape[0], len(self.layout.names)))
        full[:, self.search_index] = x
        full[:, self.lin[self._a]] = self.solve_linear(x)
        return full[:, self.layout.free]


def make_objective(
    model: HitchModel, sim: LoadCaseSimulator, layout: ParameterLayout, method: str = "auto"
) -> LinearObjective | SimulatorObjective | SeparableObjective:
    """The evaluator for ``method``: ``"auto"`` (sufficient statistics when every free parameter is
    linear, else :data:`DEFAULT_NONLINEAR_METHOD`), ``"full"`` or ``"separable"``.

    With every free parameter linear, sufficient statistics are used whatever ``method`` says
    (same cost, exactly, and nothing to separate).
    """
    if method not in ("auto", "full", "separable"):
        raise ValueError(f"unknown method {method!r}; expected 'auto', 'full' or 'separable'")
    free = set(layout.free.tolist())
    if not any(i in free for i in model.nonlinear_index.tolist()):
        return LinearObjective(model, sim, layout)
    if method == "auto":
        method = DEFAULT_NONLINEAR_METHOD
    if method == "separable":
        return SeparableObjective(model, sim, layout)
    return SimulatorObjective(model, sim, layout)
