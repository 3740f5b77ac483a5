"""Plots of fits and load-transfer analyses, as PNG and SVG.

Every figure is a :class:`matplotlib.figure.Figure` with its own Agg canvas: pyplot is never
imported, so no global figure state leaks between calls (or threads) and no display is needed.
SVG files carry no date and use a fixed hash salt for their element ids, so the same data give
byte-identical files.

Plot names (each plot is written as ``<name>.png``, ``<name>.svg`` or both) are
deterministic, so a service can serve ``plots/{name}.png``:

============================  =================================================================
``fit_<run>``                 measured vs fitted F_xh of one run, residual beneath
``convergence_<payload>kg``   PSO best cost per iteration of every restart (log scale);
                              ``convergence_all`` for a single group without payload
``coefficients``              fitted coefficients against payload, one panel per parameter
``peaks_vs_speed``            peak |F_xh|, RMS F_xh and peak |load transfer| against initial
                              speed per payload, with linear trends (thesis Figs. 3.5-3.7)
``load_transfer_<run>``       F_zh, trailer axle load (measured and from the equations) and
                              the load transfer of one run over time
``closed_loop_<payload>kg``   measured and closed-loop F_xh and tractor speed of every run of a
                              load case that has the loop's inputs (the fitted model in place of
                              the semitrailer, ``docs/closed-loop.md``)
============================  =================================================================

``<run>`` is the run name with every character outside ``A-Z a-z 0-9 . _ -`` replaced by ``_``
(see :func:`safe_name`); a name longer than :data:`SAFE_NAME_MAX` characters is cut and ends
in ``_`` and ten hex digits of the full name's SHA-256, so file names stay well below the
255 bytes file systems allow and two long names sharing a prefix stay apart. A plot whose
name another plot of the same report already took gets ``-2``, ``-3`` and so on.
``<payload>`` is the payload in kg as an integer when it is one (``20000``), else with ``.``
replaced by ``p``.

A report's plots can be named without drawing any: :func:`plot_data` gathers what each is
drawn from (:class:`PlotData`, saved beside the report as :data:`PLOT_DATA_FILE`), its
:attr:`PlotData.names` are the plots, :func:`draw_plot` draws one of them (a server draws each
when it is first asked for) and :func:`write_plots` all (the command line).

How the figures are drawn and saved fast: :mod:`optim.figures`. Every figure has its own
canvas and pyplot is never used, but matplotlib keeps some state per process (its math-text
parser), so threads take turns: :func:`write_plots` draws each plot under
:func:`optim.figures.drawing`, and so must a caller of :func:`draw_plot` in a threaded server.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import TYPE_CHECKING, Any

import numpy as np

from model.hitch import get_model
from model.run import Run
from optim.figures import (
    DPI,
    PLOT_FORMATS,
    PixelColumns,
    drawing,
    figure_bytes,
    grid,
    mark_reusable,
    new_figure,
    pin_axis_labels,
    pixel_columns,
    png_bytes,
    reused,
    save_figure,
)

if TYPE_CHECKING:  # matplotlib is imported when a figure is drawn (optim/figures.py)
    from matplotlib.figure import Figure

__all__ = [
    "COEFFICIENTS",
    "DPI",
    "PEAKS_VS_SPEED",
    "PLOT_DATA_FILE",
    "PLOT_FORMATS",
    "PixelColumns",
    "PlotData",
    "PlotDataError",
    "coefficients_figure",
    "convergence_figure",
    "closed_loop_figure",
    "closed_loop_plot_name",
    "convergence_plot_name",
    "draw_plot",
    "figure_bytes",
    "fit_figure",
    "fit_plot_name",
    "load_transfer_figure",
    "load_transfer_plot_name",
    "peaks_vs_speed_figure",
    "plot_data",
    "read_plot_names",
    "png_bytes",
    "safe_name",
    "save_figure",
    "write_analysis_plots",
    "write_fit_plots",
    "write_plots",
]

COEFFICIENTS = "coefficients"
PEAKS_VS_SPEED = "peaks_vs_speed"

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]")

SAFE_NAME_MAX = 100
"""Longest :func:`safe_name` (characters, all ASCII): with the longest prefix
(``load_transfer_``), a ``-<n>`` for a taken name and the extension, a plot's file name stays
near 120 bytes, and within the 200 characters the service accepts for a plot name."""

_HASH_DIGITS = 10


def safe_name(text: str) -> str:
    """``text`` as a file-name fragment: characters outside ``[A-Za-z0-9._-]`` become ``_``.

    Fragments longer than :data:`SAFE_NAME_MAX` keep their first characters and end in ``_``
    and the first ten hex digits of the SHA-256 of ``text`` (the full name, so two long names
    that differ only after the cut still get different fragments); shorter ones are unchanged.
    """
    out = _UNSAFE.sub("_", str(text)).strip(".")
    if len(out) > SAFE_NAME_MAX:
        digest = hashlib.sha256(str(text).encode("utf-8", "surrogatepass")).hexdigest()
        out = out[:SAFE_NAME_MAX - _HASH_DIGITS - 1] + "_" + digest[:_HASH_DIGITS]
    return out or "run"


def payload_slug(payload_kg: float | None) -> str:
    """``20000kg`` for 20 000 kg, ``12500p5kg`` for 12 500.5 kg, ``all`` for no payload."""
    if payload_kg is None:
        return "all"
    if float(payload_kg).is_integer():
        return f"{int(payload_kg)}kg"
    return f"{payload_kg:g}".replace(".", "p").replace("-", "m") + "kg"


def fit_plot_name(run_name: str) -> str:
    return f"fit_{safe_name(run_name)}"


def convergence_plot_name(payload_kg: float | None) -> str:
    return f"convergence_{payload_slug(payload_kg)}"


def closed_loop_plot_name(payload_kg: float | None) -> str:
    return f"closed_loop_{payload_slug(payload_kg)}"


def load_transfer_plot_name(run_name: str) -> str:
    return f"load_transfer_{safe_name(run_name)}"


def _payload_label(payload_kg: float | None) -> str:
    return "all runs" if payload_kg is None else f"{payload_kg / 1e3:g} t"


# -- fit plots ----------------------------------------------------------------------------------

def fit_figure(
    time_s: np.ndarray,
    measured_N: np.ndarray,
    fitted_N: np.ndarray,
    *,
    title: str = "",
    model: str = "model",
    others: Mapping[str, np.ndarray] | None = None,
    window: np.ndarray | None = None,
    onset_s: float | None = None,
    reuse: Figure | None = None,
) -> Figure:
    """Measured and fitted F_xh over time, the residual (fitted - measured) beneath.

    Parameters
    ----------
    others
        Compared models' predictions (name -> F_xh), drawn dashed.
    window
        Boolean mask of the samples fitted; the rest is shaded grey.
    onset_s
        Brake onset, marked with a vertical line.
    reuse
        A figure an earlier call returned and that is no longer needed (saved): it is redrawn
        with these data and returned, which is faster than a new figure and gives the same
        files. Anything else is ignored.
    """
    axes = reused(reuse, "fit")
    if axes is None:
        fig = new_figure(8.0, 5.5)
        axes = grid(fig, 2, 1, left_in=0.95, top_in=0.35, hgap_in=0.15, sharex=True,
                     height_ratios=[3, 1.4])
        pin_axis_labels(fig, axes)
        mark_reusable(fig, "fit", axes)
        top, bottom = axes
        for ax in axes:
            ax.grid(True, lw=0.3)
        top.set_ylabel("F_xh (kN)")
        bottom.set_ylabel("residual (kN)")
        bottom.set_xlabel("time (s)")
    else:
        fig = reuse
    top, bottom = axes
    cols = pixel_columns(fig, top, time_s)
    top.plot(*cols.reduce(measured_N / 1e3), color="black", lw=1.6, label="measured")
    top.plot(*cols.reduce(fitted_N / 1e3), color="tab:red", lw=1.2, label=f"{model} (fitted)")
    for i, (name, pred) in enumerate((others or {}).items()):
        top.plot(*cols.reduce(pred / 1e3), lw=1.0, ls="--", color=f"C{i % 10}",
                 label=f"{name} (fitted)")
        bottom.plot(*cols.reduce((pred - measured_N) / 1e3), lw=0.8, ls="--", color=f"C{i % 10}")
    bottom.plot(*cols.reduce((fitted_N - measured_N) / 1e3), color="tab:red", lw=1.0)
    bottom.axhline(0.0, color="black", lw=0.6)
    for ax in (top, bottom):
        if window is not None and not np.all(window):
            _shade_outside(ax, time_s, window)
        if onset_s is not None:
            ax.axvline(onset_s, color="grey", lw=0.8, ls=":")
    top.legend(loc="best", fontsize="small")
    top.set_title(title, y=1.0)  # an explicit y skips re-measuring the axes for it
    return fig


def closed_loop_figure(runs: Sequence[Mapping[str, Any]], *, title: str = "",
                       reuse: Figure | None = None) -> Figure:
    """Measured (solid) and closed-loop (dashed) F_xh and tractor speed of several runs.

    Parameters
    ----------
    runs
        Per run: ``name``, ``time_s``, ``measured_N``, ``loop_N``, ``measured_mps``,
        ``loop_mps`` (the loop's series may be ``None`` for an unstable loop, drawn up to where
        it left the plausible range: ``unstable_at_s``).
    reuse
        As :func:`fit_figure`.
    """
    axes = reused(reuse, "closed_loop")
    if axes is None:
        fig = new_figure(8.0, 6.0)
        axes = grid(fig, 2, 1, left_in=0.95, top_in=0.35, hgap_in=0.15, sharex=True)
        pin_axis_labels(fig, axes)
        mark_reusable(fig, "closed_loop", axes)
        for ax in axes:
            ax.grid(True, lw=0.3)
        axes[0].set_ylabel("F_xh (kN)")
        axes[1].set_ylabel("tractor speed (m/s)")
        axes[1].set_xlabel("time (s)")
    else:
        fig = reuse
    top, bottom = axes
    for i, r in enumerate(runs):
        color = f"C{i % 10}"
        t = np.asarray(r["time_s"])
        cols = pixel_columns(fig, top, t)
        end = r.get("unstable_at_s")
        keep = np.ones(t.size, bool) if end is None else t <= end
        top.plot(*cols.reduce(np.asarray(r["measured_N"]) / 1e3), color=color, lw=1.4,
                 label=f"{r['name']} measured")
        bottom.plot(*cols.reduce(np.asarray(r["measured_mps"])), color=color, lw=1.4)
        top.plot(t[keep], np.asarray(r["loop_N"])[keep] / 1e3, color=color, lw=1.0, ls="--",
                 label=f"{r['name']} closed loop" + ("" if end is None else " (unstable)"))
        bottom.plot(t[keep], np.asarray(r["loop_mps"])[keep], color=color, lw=1.0, ls="--")
    top.legend(loc="best", fontsize="x-small", ncol=2)
    top.set_title(title, y=1.0)
    return fig


def _shade_outside(ax, t: np.ndarray, window: np.ndarray) -> None:
    inside = np.flatnonzero(window)
    if inside.size == 0:
        return
    t0, t1 = t[inside[0]], t[inside[-1]]
    if t0 > t[0]:
        ax.axvspan(t[0], t0, color="0.9", lw=0)
    if t1 < t[-1]:
        ax.axvspan(t1, t[-1], color="0.9", lw=0)


def convergence_figure(history: Sequence[Sequence[float]], *, title: str = "",
                       best_restart: int | None = None, oracle_cost_N: float | None = None,
                       reuse: Figure | None = None) -> Figure:
    """Best cost per iteration of each restart, log scale; the oracle's cost as a line.

    ``reuse``: as for :func:`fit_figure`, an earlier convergence figure to redraw.
    """
    axes = reused(reuse, "convergence")
    if axes is None:
        fig = new_figure(7.0, 4.2)
        ax = grid(fig, left_in=0.95, top_in=0.35)
        pin_axis_labels(fig, [ax])
        mark_reusable(fig, "convergence", [ax])
        ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel("best cost: RMS residual (N)")
        ax.grid(True, which="both", lw=0.3)
    else:
        fig, (ax,) = reuse, axes
        ax.set_prop_cycle(None)  # restart 0 takes the first colour again
    for r, h in enumerate(history):
        h = np.asarray(h, dtype=float)
        if h.size == 0:
            continue
        lw = 1.8 if r == best_restart else 1.0
        label = f"restart {r}" + (" (kept)" if r == best_restart else "")
        cols = pixel_columns(fig, ax, np.arange(1, h.size + 1))
        ax.plot(*cols.reduce(np.where(h > 0, h, np.nan)), lw=lw, label=label)
    if oracle_cost_N is not None and math.isfinite(oracle_cost_N) and oracle_cost_N > 0:
        ax.axhline(oracle_cost_N, color="black", ls="--", lw=0.9, label="least-squares optimum")
    ax.set_title(title, y=1.0)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="upper right", fontsize="small")
    return fig


def coefficients_figure(load_cases: Sequence, *, title: str = "") -> Figure:
    """Fitted coefficients against payload, one panel per parameter, standard errors as bars.

    ``load_cases`` are :class:`optim.result.LoadCaseFit` (anything with ``payload_kg``,
    ``parameters``, ``std_errors``, ``units``, ``oracle_parameters``, ``fixed``).
    """
    names: list[str] = []
    for lc in load_cases:
        names += [n for n in lc.parameters if n not in names]
    n = max(len(names), 1)
    cols = min(3, n)
    rows = math.ceil(n / cols)
    legend_in = 0.35 if names else 0.0
    fig = new_figure(3.5 * cols, 2.6 * rows + 0.5)
    axes = np.atleast_1d(grid(fig, rows, cols, squeeze=False, left_in=0.95, right_in=0.15,
                               top_in=0.65 if title else 0.35, bottom_in=0.5 + legend_in,
                               hgap_in=0.8, wgap_in=1.05)).ravel()
    x = np.array([np.nan if lc.payload_kg is None else lc.payload_kg / 1e3 for lc in load_cases])
    if np.all(np.isnan(x)):
        x = np.arange(len(load_cases), dtype=float)
    for ax, name in zip(axes, names, strict=False):
        y = np.array([lc.parameters.get(name, np.nan) for lc in load_cases], dtype=float)
        err = np.array([_num(lc.std_errors.get(name)) for lc in load_cases], dtype=float)
        fixed = np.array([name in (lc.fixed or {}) for lc in load_cases])
        free = ~fixed
        ax.errorbar(x[free], y[free], yerr=np.where(np.isfinite(err[free]), err[free], 0.0),
                    fmt="o-", color="tab:blue", capsize=3, ms=5, label="fitted ± 1 s.e.")
        if fixed.any():
            ax.plot(x[fixed], y[fixed], "s", color="grey", ms=5, label="fixed")
        oracle = np.array([_num((lc.oracle_parameters or {}).get(name)) for lc in load_cases])
        if np.isfinite(oracle).any():
            ax.plot(x, oracle, "x", color="black", ms=7, label="least squares")
        unit = next((lc.units.get(name) for lc in load_cases if lc.units.get(name)), "")
        ax.set_title(name, y=1.0)
        ax.set_ylabel(unit)
        ax.set_xlabel("payload (t)")
        ax.grid(True, lw=0.3)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-3, 4))
    for ax in axes[len(names):]:
        ax.set_visible(False)
    if names:
        handles, labels = axes[0].get_legend_handles_labels()
        fig.legend(handles, labels, loc="lower center", ncols=len(labels), fontsize="small",
                   bbox_to_anchor=(0.5, 0.0), borderaxespad=0.3)
    if title:
        fig.suptitle(title)
    return fig


def _num(v) -> float:
    return float("nan") if v is None else float(v)


def _predict(model_name: str, model_options: Mapping, parameters: Mapping[str, float],
             run: Run) -> np.ndarray:
    model = get_model(model_name, **dict(model_options or {}))
    theta = np.array([[parameters[n] for n in model.param_names]], dtype=float)
    return model.predict(theta, run)[0]


def _predict_compared(name: str, options: Mapping, parameters: Mapping[str, float],
                      run: Run) -> np.ndarray | None:
    """A compared model's prediction with the options the report records it was fitted with;
    ``None`` when the model cannot be rebuilt with them or predict this run (an overlay is not
    worth failing the report for)."""
    try:
        model = get_model(name, **dict(options))
    except (KeyError, ValueError):
        return None
    if set(model.param_names) != set(parameters):
        return None
    try:
        return _predict(name, options, parameters, run)
    except (KeyError, ValueError):  # RunFormatError is a ValueError
        return None


def fit_predictions(report, runs: Sequence[Run]) -> dict[str, dict[str, np.ndarray]]:
    """Run name -> model name -> predicted F_xh with the fitted coefficients of its load case.

    The primary model comes first; compared models follow where the report has their
    coefficients. Runs of the report absent from ``runs`` are left out.
    """
    by_name = {r.name: r for r in runs}
    comparison = {c.payload_kg: c for c in report.comparison}
    out: dict[str, dict[str, np.ndarray]] = {}
    for lc in report.load_cases:
        comp = comparison.get(lc.payload_kg)
        for name in lc.runs:
            run = by_name.get(name)
            if run is None:
                continue
            preds = {lc.model: _predict(lc.model, lc.model_options, lc.parameters, run)}
            if comp is not None:
                for other, params in comp.parameters.items():
                    if other != lc.model and params:
                        pred = _predict_compared(other, comp.model_options.get(other, {}),
                                                 params, run)
                        if pred is not None:
                            preds[other] = pred
            out[name] = preds
    return out


def _window_mask(run: Run, settings: Mapping) -> np.ndarray | None:
    w = settings.get("window_s") if settings else None
    if not w:
        return None
    return run.window(w[0], w[1])


def _unique(name: str, used: set[str]) -> str:
    """``name``, or ``name-2``, ``name-3``... if another plot already took it."""
    candidate, k = name, 2
    while candidate in used:
        candidate, k = f"{name}-{k}", k + 1
    used.add(candidate)
    return candidate


# -- analysis plots -----------------------------------------------------------------------------

def peaks_vs_speed_figure(analysis, *, title: str = "") -> Figure:
    """Peak |F_xh|, RMS F_xh (thesis Table 3's measure) and peak |dW_T2| against initial speed,
    per payload, with trend lines.

    ``analysis`` is a :class:`optim.analysis.LoadTransferAnalysis`, or anything with its
    ``trends`` (objects with the fields of :class:`optim.analysis.SpeedTrend`).
    """
    fig = new_figure(14.0, 4.4)
    axes = grid(fig, 1, 3, left_in=1.0, right_in=0.15, top_in=0.4, wgap_in=1.1)
    quantities = (("peak_abs_hitch_fx_N", "peak |F_xh| (kN)"),
                  ("rms_hitch_fx_N", "RMS F_xh, 9 s after brake onset (kN)"),
                  ("peak_abs_load_transfer_N", "peak |load transfer| (kN)"))
    trends = {(t.payload_kg, t.quantity): t for t in reversed(analysis.trends)}  # first wins
    payloads = list(dict.fromkeys(t.payload_kg for t in analysis.trends))
    for ax, (quantity, ylabel) in zip(axes, quantities, strict=True):
        for i, payload in enumerate(payloads):
            trend = trends.get((payload, quantity))
            if trend is None:
                continue
            color = f"C{i % 10}"
            x = np.array(trend.speeds_kmh)
            ax.plot(x, np.array(trend.values) / 1e3, "o", color=color)
            label = _payload_label(payload)
            if trend.slope_per_kmh is not None:
                xs = np.array([x.min(), x.max()])
                ax.plot(xs, (trend.slope_per_kmh * xs + trend.intercept) / 1e3, "-", color=color)
                r2 = "n/a" if trend.r2 is None else f"{trend.r2:.3f}"
                label += f": {trend.slope_per_kmh / 1e3:.3g} kN/(km/h), R² {r2}"
            ax.plot([], [], "o-", color=color, label=label)
        ax.set_xlabel("initial speed (km/h)")
        ax.set_ylabel(ylabel)
        ax.grid(True, lw=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    fig.suptitle(title or "Against initial speed, per payload")
    return fig


def load_transfer_figure(run_lt, *, title: str = "", reuse: Figure | None = None) -> Figure:
    """F_zh and trailer axle load (equations and measured) and dW_T2 of one run over time.

    ``run_lt`` is an :class:`optim.analysis.RunLoadTransfer`; ``reuse``: as for
    :func:`fit_figure`, an earlier load-transfer figure to redraw.
    """
    axes = reused(reuse, "load_transfer")
    if axes is None:
        fig = new_figure(8.0, 7.0)
        axes = grid(fig, 3, 1, left_in=0.95, top_in=0.35, hgap_in=0.15, sharex=True)
        pin_axis_labels(fig, axes)
        mark_reusable(fig, "load_transfer", axes)
        a, b, c = axes
        a.set_ylabel("F_zh (kN)")
        b.set_ylabel("trailer axle load (kN)")
        c.set_ylabel("load transfer (kN)")
        c.set_xlabel("time (s)")
        for ax in axes:
            ax.grid(True, lw=0.3)
    else:
        fig = reuse
    a, b, c = axes
    cols = pixel_columns(fig, a, run_lt.time_s)
    if run_lt.hitch_fz_measured_N is not None:
        a.plot(*cols.reduce(run_lt.hitch_fz_measured_N / 1e3), color="black", lw=1.4,
               label="measured (Fz_H)")
    a.plot(*cols.reduce(run_lt.hitch_fz_model_N / 1e3), color="tab:red", lw=1.1, label="Eq. 2")
    if run_lt.axle_load_measured_N is not None:
        b.plot(*cols.reduce(run_lt.axle_load_measured_N / 1e3), color="black", lw=1.4,
               label=f"measured ({run_lt.axle_load_channel})")
    b.plot(*cols.reduce(run_lt.axle_load_model_N / 1e3), color="tab:red", lw=1.1, label="Eq. 3")
    c.plot(*cols.reduce(run_lt.load_transfer_N / 1e3), color="tab:blue", lw=1.1,
           label=f"dW_T2 (a_x2 from {run_lt.accel_source})")
    for ax in axes:
        ax.legend(loc="best", fontsize="small")
    payload = "" if run_lt.payload_kg is None else f", {run_lt.payload_kg / 1e3:g} t"
    speed = "" if run_lt.speed_kmh is None else f", {run_lt.speed_kmh:g} km/h"
    a.set_title(title or f"Load transfer, {run_lt.name}{payload}{speed}", y=1.0)
    return fig




# -- the plots of a report: named without drawing, drawn one at a time ----------------------------

PLOT_DATA_FILE = "plot-data.npz"
"""The name :func:`optim.report.write_report` gives a report's :class:`PlotData` file."""

PLOT_DATA_VERSION = 1
"""Layout of a plot-data file; a file of another version is refused (:class:`PlotDataError`)."""


class PlotDataError(ValueError):
    """A plot-data file that cannot be read: missing, damaged, not one, or of another version."""


@dataclass(frozen=True, eq=False)
class _Plot:
    kind: str
    args: dict[str, Any]  # text and numbers, JSON
    arrays: dict[str, np.ndarray]  # the series; an optional one that is missing is absent


class PlotData:
    """What every plot of a report is drawn from, by plot name, in the report's order.

    Made by :func:`plot_data` from the report, its runs and their load-transfer analysis:
    the predictions of the fitted models, the measured series, titles, PSO histories and
    coefficients, so drawing needs neither the runs nor the models again. :attr:`names` are
    the plots that can be drawn (``<name>`` of ``plots/<name>.png``), :func:`draw_plot` draws
    one, :func:`write_plots` writes them all.

    :meth:`save` writes one ``.npz`` file: every series as the float64 array it was (stored
    once when two plots share it), the rest as JSON, no pickles. A plot drawn from a loaded
    file is, byte for byte, the plot drawn from the runs.
    """

    def __init__(self, plots: Mapping[str, _Plot] | None = None) -> None:
        self._plots = dict(plots or {})

    @property
    def names(self) -> list[str]:
        """Every plot that can be drawn, in the order the report shows them."""
        return list(self._plots)

    def __contains__(self, name: object) -> bool:
        return name in self._plots

    def __len__(self) -> int:
        return len(self._plots)

    def kind(self, name: str) -> str:
        """``fit``, ``convergence``, ``coefficients``, ``peaks_vs_speed``, ``load_transfer`` or
        ``closed_loop``."""
        return self._plot(name).kind

    def _plot(self, name: str) -> _Plot:
        try:
            return self._plots[name]
        except KeyError:
            raise KeyError(f"no plot {name!r}; the plots are: "
                           f"{', '.join(self._plots) or 'none'}") from None

    def save(self, path: str | Path) -> Path:
        """Write the data to ``path`` (an ``.npz`` file); returns the path."""
        arrays: dict[str, np.ndarray] = {}
        keys: dict[int, str] = {}  # id(array) -> key: the time axis of a run is stored once
        index = []
        for name, plot in self._plots.items():
            refs = {}
            for field_name, array in plot.arrays.items():
                key = keys.get(id(array))
                if key is None:
                    key = keys[id(array)] = f"a{len(keys)}"
                    arrays[key] = array
                refs[field_name] = key
            index.append({"name": name, "kind": plot.kind, "args": plot.args, "arrays": refs})
        doc = json.dumps({"version": PLOT_DATA_VERSION, "plots": index}, default=_json_scalar)
        arrays["index"] = np.frombuffer(doc.encode("utf-8"), dtype=np.uint8)
        path = Path(path)
        with path.open("wb") as fh:
            np.savez(fh, **arrays)
        return path

    @classmethod
    def load(cls, path: str | Path, names: Iterable[str] | None = None) -> PlotData:
        """Read a file :meth:`save` wrote.

        Parameters
        ----------
        names
            Read only these plots (the others are left out of the result: their series are
            not read at all); default every plot.

        Raises
        ------
        PlotDataError
            The file is missing, damaged or not a plot-data file (the message names it).
        KeyError
            A name in ``names`` that the file has no plot of.
        """
        path = Path(path)
        with _opened(path) as npz:
            entries = _index(npz, path)
            wanted = list(entries) if names is None else list(names)
            unknown = [n for n in wanted if n not in entries]
            if unknown:
                raise KeyError(f"{path} has no plot {', '.join(map(repr, unknown))}; it has: "
                               f"{', '.join(entries) or 'none'}")
            read: dict[str, np.ndarray] = {}
            plots = {}
            for name in wanted:
                entry = entries[name]
                arrays = {}
                for field_name, key in entry["arrays"].items():
                    if key not in read:
                        read[key] = npz[key]
                    arrays[field_name] = read[key]
                plots[name] = _Plot(entry["kind"], entry["args"], arrays)
        return cls(plots)


def read_plot_names(path: str | Path) -> list[str]:
    """The plots a file :meth:`PlotData.save` wrote can draw, without reading their series.

    Raises
    ------
    PlotDataError
        As :meth:`PlotData.load`.
    """
    path = Path(path)
    with _opened(path) as npz:
        return list(_index(npz, path))


@contextmanager
def _opened(path: Path):
    """The ``.npz`` at ``path``, every way it can fail to read a :class:`PlotDataError`."""
    try:
        # The file is opened here: np.load leaves its own handle open when the zip is damaged.
        with path.open("rb") as fh, np.load(fh, allow_pickle=False) as npz:
            yield npz
    except (PlotDataError, KeyError):
        raise
    except FileNotFoundError:
        raise PlotDataError(f"{path}: no such plot-data file") from None
    except (OSError, ValueError, TypeError, AttributeError, zipfile.BadZipFile) as exc:
        raise PlotDataError(f"{path}: not a readable plot-data file "
                            f"({type(exc).__name__}: {exc})") from None


def _index(npz, path: Path) -> dict[str, dict[str, Any]]:
    """Plot name -> its entry (kind, args, array keys), checked."""
    if "index" not in npz.files:
        raise PlotDataError(f"{path}: not a plot-data file (no index)")
    doc = json.loads(npz["index"].tobytes().decode("utf-8"))
    version = doc.get("version") if isinstance(doc, dict) else None
    if version != PLOT_DATA_VERSION:
        raise PlotDataError(f"{path}: plot-data version {version!r}, expected "
                            f"{PLOT_DATA_VERSION}")
    entries = {}
    try:
        for entry in doc["plots"]:
            name, kind, args, arrays = (entry["name"], entry["kind"], entry["args"],
                                        entry["arrays"])
            if kind not in _DRAWERS or not isinstance(args, dict):
                raise PlotDataError(f"{path}: plot {name!r} is of unknown kind {kind!r}")
            missing = [k for k in arrays.values() if k not in npz.files]
            if missing:
                raise PlotDataError(f"{path}: plot {name!r} lacks its series "
                                    f"{', '.join(map(str, missing))}")
            entries[name] = entry
    except (KeyError, TypeError, AttributeError) as exc:
        raise PlotDataError(f"{path}: a malformed plot-data index ({type(exc).__name__}: "
                            f"{exc})") from None
    return entries


def _json_scalar(value):
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON")


def _float_array(values) -> np.ndarray:
    return np.asarray(values, dtype=float)


def _fit_plots(report, runs: Sequence[Run]) -> dict[str, _Plot]:
    """Fit per run, convergence per load case, coefficients (names as :func:`_unique` gives)."""
    plots: dict[str, _Plot] = {}
    by_name = {r.name: r for r in runs}
    predictions = fit_predictions(report, runs)
    used: set[str] = set()
    for lc in report.load_cases:
        for name in lc.runs:
            run, preds = by_name.get(name), predictions.get(name)
            if run is None or not preds or run.hitch_fx_N is None:
                continue
            others = [k for k in preds if k != lc.model]
            metrics = lc.per_run_by_name().get(name)
            subtitle = ""
            if metrics is not None:
                subtitle = (f": NRMSE {metrics.nrmse_pct:.2f} %, R² {metrics.r2:.4f}, "
                            f"thesis metric {metrics.rms_error_pct:.3g} %")
            arrays = {"time_s": run.time_s, "measured_N": run.hitch_fx_N,
                      "fitted_N": preds[lc.model]}
            arrays.update({f"other_{i}": preds[k] for i, k in enumerate(others)})
            window = _window_mask(run, report.settings)
            if window is not None:
                arrays["window"] = window
            plots[_unique(fit_plot_name(name), used)] = _Plot("fit", {
                "title": f"{name} ({_payload_label(lc.payload_kg)}){subtitle}",
                "model": lc.model, "others": others, "onset_s": run.brake_onset_s,
            }, arrays)
        loop = _closed_loop_plot(lc, [by_name[n] for n in lc.runs if n in by_name],
                                 report.settings)
        if loop is not None:
            plots[_unique(closed_loop_plot_name(lc.payload_kg), used)] = loop
        if lc.pso.history:
            plots[_unique(convergence_plot_name(lc.payload_kg), used)] = _Plot("convergence", {
                "title": f"PSO convergence, {lc.model}, {_payload_label(lc.payload_kg)}",
                "best_restart": lc.pso.best_restart, "oracle_cost_N": lc.oracle_cost_rms_N,
                "restarts": len(lc.pso.history),
            }, {f"restart_{i}": _float_array(h) for i, h in enumerate(lc.pso.history)})
    if report.load_cases:
        plots[COEFFICIENTS] = _Plot("coefficients", {
            "title": f"{report.model}: fitted coefficients",
            "load_cases": [{"payload_kg": lc.payload_kg, "parameters": dict(lc.parameters),
                            "std_errors": dict(lc.std_errors), "units": dict(lc.units),
                            "oracle_parameters": dict(lc.oracle_parameters or {}) or None,
                            "fixed": dict(lc.fixed or {}) or None}
                           for lc in report.load_cases],
        }, {})
    return plots


def _closed_loop_plot(lc, runs: Sequence[Run], settings: Mapping) -> _Plot | None:
    """The load case's closed-loop plot: its fitted coefficients' loop run again (one particle
    over the runs with the loop's inputs), ``None`` when the report has no closed loop."""
    from optim.closed_loop_metrics import evaluate_closed_loop

    if not runs or not (lc.closed_loop or {}).get("available"):
        return None
    try:
        model = get_model(lc.model, **dict(lc.model_options or {}))
        theta = np.array([lc.parameters[n] for n in model.param_names], dtype=float)
    except (KeyError, ValueError):
        return None
    ev = evaluate_closed_loop(model, theta, runs, mode=lc.closed_loop.get("mode", "tyre-forces"))
    if ev.result is None:
        return None
    res, inp = ev.result, ev.result.inputs
    arrays: dict[str, np.ndarray] = {}
    entries = []
    for i, name in enumerate(inp.names):
        n = int(inp.n_samples[i])
        run = next(r for r in runs if r.name == name)
        arrays.update({f"time_s_{i}": run.time_s, f"measured_N_{i}": run.hitch_fx_N,
                       f"loop_N_{i}": res.hitch_fx_N[0, i, :n].copy(),
                       f"measured_mps_{i}": run.speed_mps,
                       f"loop_mps_{i}": res.speed_mps[0, i, :n].copy()})
        at = float(res.unstable_at_s[0, i])
        entries.append({"name": name, "unstable_at_s": None if math.isnan(at) else at})
    return _Plot("closed_loop", {
        "title": f"closed loop, {lc.model}, {_payload_label(lc.payload_kg)}",
        "runs": entries}, arrays)


_LOAD_TRANSFER_SERIES = ("time_s", "hitch_fz_model_N", "hitch_fz_measured_N",
                         "axle_load_model_N", "axle_load_measured_N", "load_transfer_N")
_TREND_FIELDS = ("payload_kg", "quantity", "runs", "speeds_kmh", "values", "slope_per_kmh",
                 "intercept", "r2")


def _analysis_plots(analysis, run_names: Iterable[str] | None = None) -> dict[str, _Plot]:
    """``peaks_vs_speed`` and one ``load_transfer_<run>`` per run (or per ``run_names``)."""
    plots: dict[str, _Plot] = {}
    used: set[str] = set()
    if analysis.trends:
        used.add(PEAKS_VS_SPEED)
        plots[PEAKS_VS_SPEED] = _Plot("peaks_vs_speed", {
            "trends": [{f: getattr(t, f) for f in _TREND_FIELDS} for t in analysis.trends],
        }, {})
    wanted = None if run_names is None else set(run_names)
    for r in analysis.runs:
        if wanted is not None and r.name not in wanted:
            continue
        arrays = {f: getattr(r, f) for f in _LOAD_TRANSFER_SERIES if getattr(r, f) is not None}
        plots[_unique(load_transfer_plot_name(r.name), used)] = _Plot("load_transfer", {
            "name": r.name, "payload_kg": r.payload_kg, "speed_kmh": r.speed_kmh,
            "accel_source": r.accel_source, "axle_load_channel": r.axle_load_channel,
        }, arrays)
    return plots


def plot_data(report=None, runs: Sequence[Run] = (), analysis=None) -> PlotData:
    """Everything the plots of a report are drawn from, nothing drawn yet.

    Parameters
    ----------
    report
        A :class:`optim.result.FitReport` (its fit, convergence and coefficient plots), or
        ``None``.
    runs
        The runs it fitted: a fit plot per run given (measured against the fitted models'
        predictions, computed here).
    analysis
        Their :class:`optim.analysis.LoadTransferAnalysis` (its plots), or ``None``.

    Returns
    -------
    PlotData
        Its :attr:`~PlotData.names` are the plots of the report, in order: names as in the
        module docstring.
    """
    plots = _fit_plots(report, runs) if report is not None else {}
    if analysis is not None:
        plots.update(_analysis_plots(analysis))
    return PlotData(plots)


def _draw_fit(plot: _Plot, reuse: Figure | None) -> Figure:
    a, args = plot.arrays, plot.args
    return fit_figure(a["time_s"], a["measured_N"], a["fitted_N"], title=args["title"],
                      model=args["model"],
                      others={k: a[f"other_{i}"] for i, k in enumerate(args["others"])},
                      window=a.get("window"), onset_s=args["onset_s"], reuse=reuse)


def _draw_convergence(plot: _Plot, reuse: Figure | None) -> Figure:
    args = plot.args
    return convergence_figure([plot.arrays[f"restart_{i}"] for i in range(args["restarts"])],
                              title=args["title"], best_restart=args["best_restart"],
                              oracle_cost_N=args["oracle_cost_N"], reuse=reuse)


def _draw_coefficients(plot: _Plot, reuse: Figure | None) -> Figure:
    return coefficients_figure([SimpleNamespace(**lc) for lc in plot.args["load_cases"]],
                               title=plot.args["title"])


def _draw_peaks_vs_speed(plot: _Plot, reuse: Figure | None) -> Figure:
    return peaks_vs_speed_figure(SimpleNamespace(
        trends=[SimpleNamespace(**t) for t in plot.args["trends"]]))


def _draw_load_transfer(plot: _Plot, reuse: Figure | None) -> Figure:
    series = {f: plot.arrays.get(f) for f in _LOAD_TRANSFER_SERIES}
    return load_transfer_figure(SimpleNamespace(**plot.args, **series), reuse=reuse)


def _draw_closed_loop(plot: _Plot, reuse: Figure | None) -> Figure:
    a = plot.arrays
    runs = [{**e, **{k: a[f"{k}_{i}"] for k in ("time_s", "measured_N", "loop_N",
                                                 "measured_mps", "loop_mps")}}
            for i, e in enumerate(plot.args["runs"])]
    return closed_loop_figure(runs, title=plot.args["title"], reuse=reuse)


_DRAWERS = {"fit": _draw_fit, "closed_loop": _draw_closed_loop, "convergence": _draw_convergence,
            "coefficients": _draw_coefficients, "peaks_vs_speed": _draw_peaks_vs_speed,
            "load_transfer": _draw_load_transfer}


def draw_plot(data: PlotData, name: str, *, reuse: Figure | None = None) -> Figure:
    """The figure of plot ``name`` of ``data`` (save it with :func:`optim.figures.figure_bytes`
    or :func:`save_figure`; from threads, both under :func:`optim.figures.drawing`).

    ``reuse``: a figure an earlier call returned and that is no longer needed; a figure of the
    same kind is redrawn (faster, same files), any other is ignored.

    Raises
    ------
    KeyError
        ``data`` has no plot ``name`` (the message lists those it has).
    PlotDataError
        Its entry lacks a field (a damaged file).
    """
    plot = data._plot(name)
    try:
        return _DRAWERS[plot.kind](plot, reuse)
    except KeyError as exc:  # a loaded file whose entry lacks a field of its kind
        raise PlotDataError(f"plot {name!r}: its data lacks {exc}") from None


def write_plots(data: PlotData, out_dir: str | Path, formats: Sequence[str] = PLOT_FORMATS,
                names: Iterable[str] | None = None) -> dict[str, tuple[Path, ...]]:
    """Write every plot of ``data`` (or those of ``names``) as ``<out_dir>/<name>.<format>``.

    One figure of each kind is kept and redrawn for the next plot of that kind.

    Returns
    -------
    dict
        Plot name -> the paths written, in the order of ``formats``.
    """
    written: dict[str, tuple[Path, ...]] = {}
    figures: dict[str, Figure] = {}
    for name in data.names if names is None else names:
        kind = data.kind(name)
        with drawing():  # per plot: another thread's single plot need not wait for them all
            figures[kind] = fig = draw_plot(data, name, reuse=figures.get(kind))
            written[name] = save_figure(fig, out_dir, name, formats)
    return written


def write_fit_plots(report, runs: Sequence[Run], out_dir: str | Path,
                    formats: Sequence[str] = PLOT_FORMATS) -> dict[str, tuple[Path, ...]]:
    """Write every fit plot of ``report`` (fit per run, convergence per load case, coefficients).

    Returns
    -------
    dict
        Plot name -> (png path, svg path) (the paths of ``formats``, in their order).
    """
    return write_plots(PlotData(_fit_plots(report, runs)), out_dir, formats)


def write_analysis_plots(analysis, out_dir: str | Path, run_names: Iterable[str] | None = None,
                         formats: Sequence[str] = PLOT_FORMATS) -> dict[str, tuple[Path, ...]]:
    """Write ``peaks_vs_speed`` and one ``load_transfer_<run>`` per run (or per ``run_names``)."""
    return write_plots(PlotData(_analysis_plots(analysis, run_names)), out_dir, formats)
