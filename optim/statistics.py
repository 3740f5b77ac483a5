"""Per-run sufficient statistics of linear models: the samples are read once, the rest is small.

For a model linear in all its parameters (``velocity``, ``legacy``, ``two-mode`` with its fixed
blend), everything a fit reports follows from a few ``(k + 1) x (k + 1)`` matrices per run,
where ``k`` is the number of design columns and ``Z_r = [X_r | y_r]`` the run's windowed design
with the target appended (``docs/fitting.md``, "Sufficient statistics of linear models"):

- the triangular factor ``R_r`` of ``Z_r`` (``R_r' R_r = Z_r' Z_r``): any residual's sum of
  squares ``|Z_r v|^2 = |R_r v|^2`` with ``v = [theta; -1]``, so costs, the least-squares
  optimum, the polish and the standard errors work on stacked factors instead of samples. A
  factor instead of the Gram keeps the design's condition number unsquared;
- the triangular factor of the differenced design ``Z_r[1:] - Z_r[:-1]``, the column sums and
  the first and last rows: the residual's lag-1 autocorrelation (the standard errors'
  correction) without a pass over the residual;
- ``|Z_r|' |Z_r|``: the bound on a residual's rounding;
- the whole run's column sums of squares (the default search bounds' scale rule).

:class:`StatisticsCache` computes them once per (run, model columns, window) for a job; a
set of runs with weights combines them (:class:`LinearStatistics`): a cross-validation fold is
the load case's runs without the held-out ones, a compared model whose design columns are among
the primary's is a sub-block of the primary's statistics (:func:`column_map`).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from model.hitch import HitchModel
from model.jsonsafe import json_safe
from model.run import Run
from model.simulate import LoadCaseSimulator
from optim.timings import Stopwatch

__all__ = ["LinearStatistics", "RunStatistics", "StatisticsCache", "column_map", "scores",
           "statistics_of_simulator", "supports"]


def supports(model: HitchModel) -> bool:
    """Whether ``model``'s fits can run on per-run statistics: every parameter linear."""
    return bool(model.is_linear)


def _triangular(Z: np.ndarray, width: int) -> np.ndarray:
    """``(width, width)`` upper-triangular ``R`` with ``R'R = Z'Z`` (zero rows when ``Z`` has
    fewer rows than columns)."""
    R = np.linalg.qr(Z, mode="r") if Z.shape[0] else np.zeros((0, width))
    out = np.zeros((width, width))
    out[: R.shape[0]] = R
    return out


@dataclass(frozen=True)
class RunStatistics:
    """Sufficient statistics of one run's windowed design ``Z = [X | y]`` (unweighted).

    Attributes
    ----------
    name
        The run.
    n
        Windowed samples.
    factor
        ``(k + 1, k + 1)`` upper triangular, ``factor' factor = Z'Z``.
    diff_factor
        The same of ``Z[1:] - Z[:-1]``.
    total
        ``Z' 1``.
    first, last
        ``Z[0]``, ``Z[-1]``.
    abs_gram
        ``|Z|' |Z|``.
    whole_sq, whole_n
        Column sums of squares of the design and target over the whole run (not windowed), and
        its sample count.
    """

    name: str
    n: int
    factor: np.ndarray
    diff_factor: np.ndarray
    total: np.ndarray
    first: np.ndarray
    last: np.ndarray
    abs_gram: np.ndarray
    whole_sq: np.ndarray
    whole_n: int

    @classmethod
    def build(cls, model: HitchModel, run: Run,
              window_s: tuple[float | None, float | None] | None) -> RunStatistics:
        return cls.build_with_inputs(model, run, window_s)[0]

    @classmethod
    def build_with_inputs(cls, model: HitchModel, run: Run,
                          window_s: tuple[float | None, float | None] | None):
        """:meth:`build`, and what the model read of the run (:class:`model.hitch.RunInputs`)
        with the window's mask, for a later prediction without reading the run again."""
        """The statistics of ``run`` under ``model`` (the samples' only pass after reading).

        Raises
        ------
        ValueError
            The window holds no samples of the run (the simulator's message).
        RunFormatError
            A channel the model needs is missing.
        """
        sim = LoadCaseSimulator(model, [run], window_s=window_s)
        whole = np.column_stack([sim.inputs[0].design0, run.signal("hitch_fx")])
        return (cls.from_arrays(run.name, sim.design_stack(), sim.y, whole),
                (sim.inputs[0], sim.masks[0]))

    @classmethod
    def from_arrays(cls, name: str, X: np.ndarray, y: np.ndarray,
                    whole: np.ndarray | None = None) -> RunStatistics:
        """The statistics of the windowed design ``X`` ``(n, k)`` and target ``y`` ``(n,)``;
        ``whole`` is ``[X | y]`` over the whole run (default the windowed one)."""
        Z = np.column_stack([X, y])
        w = Z.shape[1]
        whole = Z if whole is None else whole
        return cls(
            name=name, n=int(Z.shape[0]), factor=_triangular(Z, w),
            diff_factor=_triangular(np.diff(Z, axis=0), w), total=Z.sum(axis=0),
            first=Z[0].copy(), last=Z[-1].copy(), abs_gram=np.abs(Z).T @ np.abs(Z),
            whole_sq=np.einsum("sk,sk->k", whole, whole), whole_n=int(whole.shape[0]),
        )

    def select(self, cols: Sequence[int]) -> RunStatistics:
        """The statistics of the design made of columns ``cols`` of this one (target kept)."""
        idx = [*cols, self.factor.shape[1] - 1]
        sub = np.ix_(idx, idx)
        # A column subset of a factor has the subset's Gram; re-triangularised it is its factor.
        return RunStatistics(
            name=self.name, n=self.n, factor=_triangular(self.factor[:, idx], len(idx)),
            diff_factor=_triangular(self.diff_factor[:, idx], len(idx)),
            total=self.total[idx], first=self.first[idx], last=self.last[idx],
            abs_gram=self.abs_gram[sub], whole_sq=self.whole_sq[idx], whole_n=self.whole_n,
        )

    # -- per-run scores from the statistics (``theta``: all linear coefficients) ----------
    def sums(self, theta: np.ndarray) -> dict[str, float]:
        """``n``, sums of squares of prediction, target and residual, and the target's sum."""
        v = np.append(np.asarray(theta, dtype=np.float64), -1.0)
        R = self.factor
        pred = R[:, :-1] @ v[:-1]
        resid = R @ v
        return {"n": float(self.n), "pred_sq": float(pred @ pred),
                "ref_sq": float(R[:, -1] @ R[:, -1]), "res_sq": float(resid @ resid),
                "ref_sum": float(self.total[-1])}


def scores(stats: Sequence[RunStatistics], theta: np.ndarray) -> dict[str, float]:
    """The waveform scores of the model ``theta`` on the pooled samples of ``stats`` (no weights),
    as :mod:`optim.metrics` computes them from the samples: ``rms_model_N``, ``rms_reference_N``,
    ``rmse_N``, ``nrmse_pct``, ``rms_error_pct``, ``r2``."""
    acc = {"n": 0.0, "pred_sq": 0.0, "ref_sq": 0.0, "res_sq": 0.0, "ref_sum": 0.0}
    for s in stats:
        for k, v in s.sums(theta).items():
            acc[k] += v
    n = acc["n"]
    rm, rr, re = (math.sqrt(acc["pred_sq"] / n), math.sqrt(acc["ref_sq"] / n),
                  math.sqrt(acc["res_sq"] / n))
    ss_tot = acc["ref_sq"] - acc["ref_sum"] ** 2 / n
    return {
        "rms_model_N": rm, "rms_reference_N": rr, "rmse_N": re,
        "nrmse_pct": re / rr * 100.0 if rr > 0 else float("nan"),
        "rms_error_pct": abs(rm - rr) / rm * 100.0 if rm > 0 else float("nan"),
        "r2": 1.0 - acc["res_sq"] / ss_tot if ss_tot > 0 else float("nan"),
    }


class LinearStatistics:
    """The statistics of a set of runs with weights: what a linear objective is built from.

    Parameters
    ----------
    runs
        Per run its :class:`RunStatistics` (all with the same columns).
    weights
        Per run its weight (finite, >= 0, not all zero).

    Attributes
    ----------
    runs, weights
        As given.
    weight_sum
        ``sum_r w_r n_r``.
    factor
        ``(k + 1, k + 1)`` upper triangular with ``factor' factor = sum_r (w_r / W) Z_r' Z_r``:
        the weighted design of all runs, normalised so that ``|factor v|^2`` is the cost^2.
    n_samples, n_weighted
        Windowed samples of all runs, and of the runs of positive weight.
    """

    def __init__(self, runs: Sequence[RunStatistics], weights: Sequence[float]):
        self.runs = tuple(runs)
        self.weights = np.asarray(weights, dtype=np.float64)
        if not self.runs:
            raise ValueError("a load case needs at least one run")
        counts = np.array([s.n for s in self.runs], dtype=np.float64)
        self.weight_sum = float(self.weights @ counts)
        if not self.weight_sum > 0:
            raise ValueError("all run weights are zero: nothing to fit")
        width = self.runs[0].factor.shape[1]
        stacked = np.vstack([math.sqrt(w / self.weight_sum) * s.factor
                             for s, w in zip(self.runs, self.weights, strict=True)])
        self.factor = _triangular(stacked, width)
        self.n_samples = int(counts.sum())
        self.n_weighted = int(counts[self.weights > 0].sum())

    @property
    def width(self) -> int:
        """``k + 1``: design columns and the target."""
        return int(self.factor.shape[1])

    def abs_quadratic(self, u: np.ndarray) -> float:
        """``sum_r (w_r / W) u' |Z_r|'|Z_r| u``: the squared 2-norm of ``sqrt(w / W) |Z| u``."""
        return float(sum(w / self.weight_sum * (u @ s.abs_gram @ u)
                         for s, w in zip(self.runs, self.weights, strict=True) if w > 0))

    def lag1_autocorrelation(self, theta: np.ndarray) -> float:
        """The lag-1 autocorrelation of the residual ``X theta - y`` (each run demeaned,
        pooled over the runs of positive weight with at least 3 samples, unweighted), as
        :func:`optim.polish.uncertainty` computes it from the residual itself.

        With ``d = e - mean(e)``, ``sum d_t d_{t-1} = sum d^2 - (sum (e_t - e_{t-1})^2 + d_0^2
        + d_{n-1}^2) / 2``: the differenced design's factor gives the middle sum without the
        cancellation of ``sum e_t e_{t-1}`` against ``sum e^2`` (they agree to many digits for a
        smooth residual sampled fast).
        """
        v = np.append(np.asarray(theta, dtype=np.float64), -1.0)
        num = den = 0.0
        for s, w in zip(self.runs, self.weights, strict=True):
            if w <= 0 or s.n < 3:
                continue
            mean = float(s.total @ v) / s.n
            sq = float(np.sum((s.factor @ v) ** 2)) - s.n * mean * mean
            d0, d1 = float(s.first @ v) - mean, float(s.last @ v) - mean
            gap = 0.5 * (float(np.sum((s.diff_factor @ v) ** 2)) + d0 * d0 + d1 * d1)
            num += sq - gap
            den += sq
        return num / den if den > 0 else 0.0


def statistics_of_simulator(sim: LoadCaseSimulator, theta_nl: np.ndarray | None = None
                            ) -> LinearStatistics:
    """The weighted statistics of a simulator's runs, its design at the nonlinear values
    ``theta_nl`` ``(1, n_nonlinear)`` (``None`` for a linear model): one pass over its samples."""
    X = sim.design_stack(theta_nl)
    X = X[0] if X.ndim == 3 else X
    runs = [RunStatistics.from_arrays(r.name, X[sl], sim.y[sl])
            for r, sl in zip(sim.runs, sim.slices, strict=True)]
    return LinearStatistics(runs, sim.run_weights)


def _model_key(model: HitchModel) -> tuple[type, str]:
    return type(model), json.dumps(json_safe(model.options()), sort_keys=True, default=str)


def column_map(sub: HitchModel, model: HitchModel) -> list[int] | None:
    """Positions among ``model``'s design columns of ``sub``'s, when every column of ``sub`` is
    one of ``model``'s (``legacy`` in ``velocity``); ``None`` otherwise.

    Both models must build their design the base class's way from measured F_zh (then a column
    is a function of the run's role signals and F_zh alone); the columns are compared on random
    signals, where two different functions of the signals do not agree.
    """
    if not (supports(sub) and supports(model)):
        return None
    for m in (sub, model):
        if m.fz_source != "measured" or type(m).prepare is not HitchModel.prepare:
            return None
    rng = np.random.default_rng(20260101)
    roles = set(sub.required_roles()) | set(model.required_roles())
    signals = {r: rng.standard_normal(16) for r in sorted(roles)}
    fz = signals.get("hitch_fz", rng.standard_normal(16))
    # The column hooks are what prepare() calls; here on signals made up for the comparison.
    big = model._columns({r: signals[r] for r in model._column_roles()}, fz)
    small = sub._columns({r: signals[r] for r in sub._column_roles()}, fz)
    out = []
    for j in range(small.shape[1]):
        match = [i for i in range(big.shape[1]) if np.array_equal(small[:, j], big[:, i])]
        if not match:
            return None
        out.append(match[0])
    return out


class StatisticsCache:
    """Per-run statistics of a job, computed once per (run, model columns, window).

    A model whose columns are among those of a model already cached (:func:`column_map`) gets
    its statistics as a sub-block, without touching the samples again. Register the models
    with the widest design first (:meth:`prefer`) to make that happen.
    """

    def __init__(self, clock: Stopwatch | None = None) -> None:
        self.clock = clock or Stopwatch()
        """Times the builds (stage ``statistics``)."""
        self._stats: dict[tuple, RunStatistics] = {}
        self._runs: dict[int, Run] = {}  # keeps the runs alive, so their ids stay theirs
        self._wide: list[HitchModel] = []
        self._maps: dict[tuple, tuple[tuple, list[int]] | None] = {}
        self._wide_models: dict[tuple, HitchModel] = {}
        self.passes = 0
        """Runs whose samples were read to build statistics (for tests and the benchmark)."""
        self._keep: set[tuple] = set()
        self._inputs: dict[tuple, tuple] = {}

    def keep_inputs(self, model: HitchModel) -> None:
        """Keep what ``model`` reads of each run it builds statistics for (its design), until
        :meth:`release_inputs`: the primary fit's per-run scores then predict from it instead
        of reading the runs again."""
        self._keep.add(_model_key(model))

    def inputs(self, model: HitchModel, run: Run,
               window_s: tuple[float | None, float | None] | None):
        """The kept ``(RunInputs, window mask)`` of ``run`` under ``model``, or ``None``."""
        window = None if window_s is None else tuple(window_s)
        return self._inputs.get((_model_key(model), id(run), window))

    def release_inputs(self) -> None:
        """Drop the kept inputs (they hold every sample of the runs' designs)."""
        self._keep.clear()
        self._inputs.clear()

    def prefer(self, model: HitchModel) -> None:
        """Let ``model``'s statistics serve as the full block of narrower models."""
        if supports(model) and all(_model_key(m) != _model_key(model) for m in self._wide):
            self._wide.append(model)

    def _source(self, model: HitchModel) -> tuple[tuple, list[int]] | None:
        key = _model_key(model)
        if key not in self._maps:
            self._maps[key] = None
            for wide in self._wide:
                if _model_key(wide) == key:
                    break
                cols = column_map(model, wide)
                if cols is not None:
                    self._maps[key] = (_model_key(wide), cols)
                    self._wide_models[_model_key(wide)] = wide
                    break
        return self._maps[key]

    def run(self, model: HitchModel, run: Run,
            window_s: tuple[float | None, float | None] | None) -> RunStatistics:
        """The statistics of ``run`` under ``model`` (see :meth:`RunStatistics.build`)."""
        window = None if window_s is None else tuple(window_s)
        key = (_model_key(model), id(run), window)
        got = self._stats.get(key)
        if got is None:
            source = self._source(model)
            if source is not None:
                wide_key, cols = source
                got = self.run(self._wide_models[wide_key], run, window).select(cols)
            else:
                with self.clock.stage("statistics"):
                    got, kept = RunStatistics.build_with_inputs(model, run, window)
                if key[0] in self._keep:
                    self._inputs[key] = kept
                self.passes += 1
            self._stats[key] = got
            self._runs[id(run)] = run
        return got

    def combined(self, model: HitchModel, runs: Sequence[Run],
                 window_s: tuple[float | None, float | None] | None,
                 weights: Mapping[str, float] | None) -> LinearStatistics:
        """The weighted statistics of ``runs`` (weights by run name; unlisted runs weigh 1).

        Raises
        ------
        ValueError
            As :class:`model.simulate.LoadCaseSimulator`: no runs, an empty window, a negative
            or non-finite weight, all weights zero.
        """
        if not runs:
            raise ValueError("a load case needs at least one run")
        w = [float(dict(weights or {}).get(r.name, 1.0)) for r in runs]
        bad = [r.name for r, x in zip(runs, w, strict=True) if not (math.isfinite(x) and x >= 0)]
        if bad:
            raise ValueError(f"run weights must be finite and >= 0; bad for {', '.join(bad)}")
        return LinearStatistics([self.run(model, r, window_s) for r in runs], w)
