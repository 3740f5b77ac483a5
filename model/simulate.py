"""Vectorised evaluation of a hitch model for a whole swarm over the runs of one load case.

:class:`LoadCaseSimulator` reads and checks the runs once (design matrices, F_zh, window masks,
the stacked target and per-sample weights), then evaluates any number of swarms: one vectorised
call per swarm, a loop only over the handful of runs, never over particles or samples.

The cost the fitting minimises is the weighted RMS of the residual over the windowed samples::

    cost = sqrt( sum_r w_r sum_i e_ri^2 / sum_r w_r n_r )

with ``w_r`` the run's weight and ``n_r`` its number of windowed samples; with equal weights this
is the plain RMS over all windowed samples of the load case.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import numpy as np

from model.hitch import HitchModel, RunInputs, StepKernel
from model.hitch.lag import foh_realization
from model.lag_statistics import LagRunStatistics, lagged_normal_equations, shared_run_statistics
from model.run import Run

__all__ = ["LoadCaseSimulator", "NormalEquations"]

_DT_RTOL = 1e-12
"""Runs whose sample intervals agree to this share one lag kernel."""


def _span(mask: np.ndarray) -> slice:
    idx = np.flatnonzero(mask)
    first, last = int(idx[0]), int(idx[-1])
    if last - first + 1 != idx.size:  # not expected for increasing time; keep it honest anyway
        raise ValueError("window mask is not one span of samples")
    return slice(first, last + 1)


class NormalEquations(NamedTuple):
    """Weighted sufficient statistics of the linear least-squares problem over the window.

    For linear coefficients ``b``: ``cost(b)^2 = (b G b - 2 b m + yy) / weight_sum``.

    Attributes
    ----------
    gram
        ``G = X^T W X``: ``(k, k)``, or ``(P, k, k)`` for a nonlinear model.
    moment
        ``m = X^T W y``: ``(k,)`` or ``(P, k)``.
    yy
        ``y^T W y`` (N^2).
    weight_sum
        ``sum_r w_r n_r``.
    """

    gram: np.ndarray
    moment: np.ndarray
    yy: float
    weight_sum: float


class LoadCaseSimulator:
    """A hitch model bound to the runs of one load case, ready to evaluate swarms.

    Parameters
    ----------
    model
        A catalogue model (:func:`model.hitch.get_model`).
    runs
        The runs of the load case, each with the channels the model needs and ``hitch_fx``.
    window_s
        ``(start, stop)`` in seconds relative to each run's brake onset (``None`` for an open
        end), e.g. ``(0.0, 9.0)`` for the thesis's 9 s after braking; ``None`` for whole runs.
        Predictions always start at the first sample (a lag starts there); the window only
        selects the samples the cost sees.
    weights
        Per-run weights: a mapping run name -> weight (unlisted runs weigh 1) or a sequence in the
        order of ``runs``; ``None`` for equal weights.
    exact
        Form :meth:`normal_equations` of a lagged model by convolving every design column with
        every particle's kernel (:meth:`normal_equations_exact`, the reference) instead of from
        the run's statistics computed once (:mod:`model.lag_statistics`, the default; equal to it
        to rounding).

    Attributes
    ----------
    model, runs, inputs
        The model, the runs, and what the model read from each (:class:`model.hitch.RunInputs`).
    masks
        Per run, the boolean window mask over its samples.
    y
        The stacked windowed target F_xh (N), ``(N,)``.
    sample_weights
        ``(N,)``: each windowed sample carries its run's weight.
    run_weights
        ``(n_runs,)``.
    slices
        Per run, its slice of the stacked arrays.

    Raises
    ------
    RunFormatError
        A run lacks a channel the model needs (named), or a load-transfer model a payload.
    ValueError
        No runs, a window that holds no samples of a run, a weight for an unknown run, a negative
        or non-finite weight, or all weights zero.
    """

    def __init__(
        self,
        model: HitchModel,
        runs: Sequence[Run],
        *,
        window_s: tuple[float | None, float | None] | None = None,
        weights: Mapping[str, float] | Sequence[float] | None = None,
        exact: bool = False,
    ) -> None:
        self.model = model
        self.exact = bool(exact)
        self.runs: tuple[Run, ...] = tuple(runs)
        if not self.runs:
            raise ValueError("a load case needs at least one run")
        inputs: list[RunInputs] = []
        for run in self.runs:
            run.require("hitch_fx")
            inputs.append(model.prepare(run))
        self.inputs: tuple[RunInputs, ...] = tuple(inputs)
        self.window_s = None if window_s is None else (window_s[0], window_s[1])
        self.masks: tuple[np.ndarray, ...] = tuple(self._mask(r) for r in self.runs)
        # Time increases, so a window is one span of samples: index with slices (views, no copies).
        self._spans = tuple(_span(m) for m in self.masks)
        self.run_weights = self._run_weights(weights)

        counts = [int(m.sum()) for m in self.masks]
        edges = np.concatenate([[0], np.cumsum(counts)])
        self.slices: tuple[slice, ...] = tuple(slice(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True))
        self._targets = [r.hitch_fx_N[sp] for r, sp in zip(self.runs, self._spans, strict=True)]
        self.y = np.concatenate(self._targets)
        self.sample_weights = np.repeat(self.run_weights, counts)
        self._weight_sum = float(np.dot(self.run_weights, counts))
        if not self._weight_sum > 0:
            raise ValueError("all run weights are zero: nothing to fit")

        # Runs of one sample rate share one lag kernel, computed once per swarm for the longest.
        groups: list[tuple[float, int, list[int]]] = []
        for i, inp in enumerate(self.inputs):
            for g, (dt, n_max, members) in enumerate(groups):
                if math.isclose(inp.dt_s, dt, rel_tol=_DT_RTOL):
                    members.append(i)
                    groups[g] = (dt, max(n_max, inp.n_samples), members)
                    break
            else:
                groups.append((inp.dt_s, inp.n_samples, [i]))
        self._dt_groups = groups
        # A response lag with a two-state realisation: its normal equations come from per-run
        # statistics (built at the first call, so a simulator that only predicts never pays).
        self._fast_lag = (not self.exact and model.n_dynamic > 0 and model.n_static_nonlinear == 0
                          and callable(getattr(model, "response_lag", None)))
        self._lag_stats: list[LagRunStatistics] | None = None
        # Without output dynamics a sample's prediction needs only that sample: evaluate the
        # windowed samples alone, through a fixed design (so not for static nonlinear
        # parameters, whose design depends on them).
        self._windowed_inputs = None
        self._residual_ops: tuple[np.ndarray, ...] | None = None
        if model.n_dynamic == 0 and model.n_static_nonlinear == 0:
            self._windowed_inputs = tuple(inp.windowed(sp)
                                          for inp, sp in zip(self.inputs, self._spans, strict=True))
            # residual = [lin, K2 lin, 1] @ [design0, design_k2, -y]^T: one product per run
            self._residual_ops = tuple(
                np.ascontiguousarray(np.column_stack(
                    [inp.design0] + ([] if inp.design_k2 is None else [inp.design_k2])
                    + [-target]).T)
                for inp, target in zip(self._windowed_inputs, self._targets, strict=True))

    # -- construction helpers --------------------------------------------------------------
    def _mask(self, run: Run) -> np.ndarray:
        if self.window_s is None:
            return np.ones(run.n_samples, dtype=bool)
        start, stop = self.window_s
        mask = run.window(start, stop)
        if not mask.any():
            onset = run.brake_onset_s
            where = f"brake onset at {onset:g} s" if onset is not None else "no brake onset (t = 0 used)"
            raise ValueError(
                f"run {run.name!r}: the window {start}..{stop} s relative to brake onset holds no "
                f"samples ({where}; the run spans {run.time_s[0]:g}..{run.time_s[-1]:g} s)"
            )
        return mask

    def _run_weights(self, weights) -> np.ndarray:
        names = [r.name for r in self.runs]
        if weights is None:
            w = np.ones(len(names))
        elif isinstance(weights, Mapping):
            unknown = sorted(set(weights) - set(names))
            if unknown:
                raise ValueError(f"weights name unknown run(s) {', '.join(map(repr, unknown))}; "
                                 f"runs of this load case: {', '.join(names)}")
            w = np.array([float(weights.get(n, 1.0)) for n in names])
        else:
            w = np.asarray(weights, dtype=np.float64).ravel()
            if w.shape[0] != len(names):
                raise ValueError(f"{w.shape[0]} weights for {len(names)} runs")
        bad = [n for n, x in zip(names, w, strict=True) if not (math.isfinite(x) and x >= 0)]
        if bad:
            raise ValueError(f"run weights must be finite and >= 0; bad for {', '.join(bad)}")
        return w

    # -- properties ------------------------------------------------------------------------
    @property
    def run_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.runs)

    @property
    def n_windowed(self) -> int:
        """Windowed samples over all runs, N."""
        return int(self.y.shape[0])

    @property
    def fast_normal_equations(self) -> bool:
        """Whether :meth:`normal_equations` of nonlinear parameters takes the lag's fast path
        (a lagged model, ``exact=False``)."""
        return self._fast_lag

    @property
    def weight_sum(self) -> float:
        """``sum_r w_r n_r``, the normaliser of the cost."""
        return self._weight_sum

    # -- evaluation ------------------------------------------------------------------------
    def _check_theta(self, theta) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=np.float64))
        if theta.ndim != 2 or theta.shape[1] != self.model.n_params:
            raise ValueError(f"theta must be (n_particles, {self.model.n_params}) for "
                             f"{list(self.model.param_names)}, got {theta.shape}")
        return theta

    def _kernels(self, theta_nl: np.ndarray | None) -> list[StepKernel | None]:
        """Per run, the shared lag kernel of its sample-rate group (``None`` without dynamics)."""
        kernels: list[StepKernel | None] = [None] * len(self.runs)
        n_dyn = self.model.n_dynamic
        if n_dyn == 0 or theta_nl is None:
            return kernels
        theta_dyn = np.atleast_2d(theta_nl)[:, :n_dyn]
        for dt, n_max, members in self._dt_groups:
            kern = StepKernel(self.model.response_kernel(theta_dyn, dt, n_max))
            for i in members:
                kernels[i] = kern
        return kernels

    def predict(self, theta) -> list[np.ndarray]:
        """Predicted F_xh (N) over whole runs: per run ``(P, n_i)`` for ``theta`` ``(P, n_params)``."""
        theta = self._check_theta(theta)
        kernels = self._kernels(theta[:, self.model.nonlinear_index] if not self.model.is_linear
                                else None)
        return [self.model.predict_inputs(theta, inp, kernel=k)
                for inp, k in zip(self.inputs, kernels, strict=True)]

    def _predict_each_windowed(self, theta) -> list[np.ndarray]:
        if self._windowed_inputs is not None:
            theta = self._check_theta(theta)
            return [self.model.predict_inputs(theta, inp) for inp in self._windowed_inputs]
        return [p[:, sp] for p, sp in zip(self.predict(theta), self._spans, strict=True)]

    def predict_windowed(self, theta) -> np.ndarray:
        """Predictions over the windowed samples, stacked like :attr:`y`: ``(P, N)``."""
        return np.concatenate(self._predict_each_windowed(theta), axis=1)

    def residuals(self, theta) -> np.ndarray:
        """Prediction minus target over the windowed samples, ``(P, N)`` (N)."""
        return self.predict_windowed(theta) - self.y[None, :]

    def residual_rms(self, theta) -> np.ndarray:
        """Weighted RMS of the windowed residual per particle, ``(P,)`` (N)."""
        if self._residual_ops is not None:
            return self._static_residual_rms(self._check_theta(theta))
        preds = self._predict_each_windowed(theta)
        acc = np.zeros(preds[0].shape[0])
        for pred, target, w in zip(preds, self._targets, self.run_weights, strict=True):
            if w == 0:
                continue
            e = pred - target[None, :]
            acc += w * np.einsum("ps,ps->p", e, e)
        return np.sqrt(acc / self._weight_sum)

    def _static_residual_rms(self, theta: np.ndarray) -> np.ndarray:
        lin = theta[:, self.model.linear_index]
        parts = [lin]
        if self.model.uses_load_transfer:
            _, k2 = self.model.split_nonlinear(theta[:, self.model.nonlinear_index])
            parts.append(k2[:, None] * lin)
        coef = np.concatenate([*parts, np.ones((theta.shape[0], 1))], axis=1)
        acc = np.zeros(theta.shape[0])
        for op, w in zip(self._residual_ops, self.run_weights, strict=True):
            if w == 0:
                continue
            e = coef @ op
            acc += w * np.einsum("ps,ps->p", e, e)
        return np.sqrt(acc / self._weight_sum)

    # -- linear structure ------------------------------------------------------------------
    def _designs(self, theta_nl) -> list[np.ndarray]:
        if self.model.is_linear:
            return [inp.design0[sp] for inp, sp in zip(self.inputs, self._spans, strict=True)]
        if theta_nl is None:
            raise ValueError(f"model {self.model.name!r} is nonlinear: give theta_nl for "
                             f"{[self.model.param_names[i] for i in self.model.nonlinear_index]}")
        theta_nl = np.atleast_2d(np.asarray(theta_nl, dtype=np.float64))
        kernels = self._kernels(theta_nl)
        return [self.model.design_inputs(inp, theta_nl, kernel=k)[:, sp, :]
                for inp, k, sp in zip(self.inputs, kernels, self._spans, strict=True)]

    def design_stack(self, theta_nl=None) -> np.ndarray:
        """Windowed design matrices of all runs stacked like :attr:`y`.

        Returns
        -------
        numpy.ndarray
            ``(N, k)`` for a linear model; ``(P, N, k)`` for ``theta_nl`` ``(P, n_nonlinear)``.
            ``design_stack(theta_nl) @ theta_lin`` equals :meth:`predict_windowed`.
        """
        return np.concatenate(self._designs(theta_nl), axis=-2)

    def normal_equations(self, theta_nl=None) -> NormalEquations:
        """Weighted normal equations of the linear coefficients over the window.

        For a model with a response lag (``lagged``), from the runs' statistics computed once
        (:class:`model.lag_statistics.LagRunStatistics`): the cost per particle does not grow
        with the run's length beyond the lag's memory. Otherwise, and with ``exact=True``,
        :meth:`normal_equations_exact`.
        """
        if self._fast_lag and theta_nl is not None:
            return self._normal_equations_lag(theta_nl)
        return self.normal_equations_exact(theta_nl)

    def normal_equations_exact(self, theta_nl=None) -> NormalEquations:
        """:meth:`normal_equations` from the lagged design columns themselves (the reference).

        Accumulated run by run, so the stacked ``(P, N, k)`` design is never held at once.
        """
        gram = moment = None
        for X, target, w in zip(self._designs(theta_nl), self._targets, self.run_weights,
                                strict=True):
            g = w * np.einsum("...sk,...sl->...kl", X, X)
            m = w * np.einsum("...sk,s->...k", X, target)
            gram = g if gram is None else gram + g
            moment = m if moment is None else moment + m
        yy = float(np.dot(self.sample_weights, self.y**2))
        return NormalEquations(gram, moment, yy, self._weight_sum)

    def _lag_statistics(self) -> list[LagRunStatistics]:
        if self._lag_stats is None:
            stats = []
            for inp, run, sp in zip(self.inputs, self.runs, self._spans, strict=True):
                cols = (inp.design0 if inp.design_k2 is None
                        else np.concatenate([inp.design0, inp.design_k2], axis=1))
                # shared with every other simulator of this run and window (a fit's folds)
                stats.append(shared_run_statistics(cols, run.hitch_fx_N, sp))
            self._lag_stats = stats
        return self._lag_stats

    def _normal_equations_lag(self, theta_nl) -> NormalEquations:
        theta_nl = np.atleast_2d(np.asarray(theta_nl, dtype=np.float64))
        theta_dyn, k2 = self.model.split_nonlinear(theta_nl)
        tau, zeta = self.model.response_lag(theta_dyn)
        P = tau.size
        lagging = tau > 0
        idx = np.flatnonzero(lagging)
        stats = self._lag_statistics()
        lagged: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        if idx.size:
            wn = 2.0 * zeta[idx] / tau[idx]
            for dt, _, members in self._dt_groups:
                members = [i for i in members if self.run_weights[i] != 0]
                if not members:
                    continue
                real = foh_realization(wn, zeta[idx], dt)
                out = lagged_normal_equations([stats[i] for i in members], real, dt)
                lagged.update(zip(members, out, strict=True))
        k = self.model.linear_index.size
        gram = np.zeros((P, k, k))
        moment = np.zeros((P, k))
        for i, (st, w) in enumerate(zip(stats, self.run_weights, strict=True)):
            if w == 0:
                continue
            m = st.n_columns
            if idx.size == P:
                G, b = lagged[i]
            else:
                G = np.broadcast_to(st.static_gram, (P, m, m)).copy()
                b = np.broadcast_to(st.static_moment, (P, m)).copy()
                if idx.size:
                    G[idx], b[idx] = lagged[i]
            if k2 is not None:
                # design = design0 + K2 design_k2: the gram of the stacked columns, folded
                G = (G[:, :k, :k] + k2[:, None, None] * (G[:, :k, k:] + G[:, k:, :k])
                     + (k2 * k2)[:, None, None] * G[:, k:, k:])
                b = b[:, :k] + k2[:, None] * b[:, k:]
            gram += w * G
            moment += w * b
        yy = float(np.dot(self.sample_weights, self.y**2))
        return NormalEquations(gram, moment, yy, self._weight_sum)
