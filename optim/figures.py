"""Figure machinery of the plots: fixed-margin frames, fast saving as PNG and SVG, a PNG encoder.

Every figure is a :class:`matplotlib.figure.Figure` with its own Agg canvas: pyplot is never
imported, so no global figure state leaks between calls (or threads) and no display is needed.
SVG files carry no date and use a fixed hash salt for their element ids, so the same data give
byte-identical files. :mod:`optim.plots` draws the figures themselves.

Speed (a fit report has some two dozen plots, and they used to take most of a fit job's time;
``bench/bench_report.py`` measures them): figures have fixed margins in inches instead of a
layout engine, which re-measured every text on each save; titles and the axis labels of the
figures drawn once per run sit at fixed places instead of being re-placed from the tick labels
at every draw; a writer keeps one figure per kind and only swaps the data
(``reuse=``), since axes and ticks cost more to build than to draw; the two files of a figure
share its tick positions and labels, computed once; long lines are decimated to what the
pixel columns can show (:class:`PixelColumns`, exact envelope); PNGs are encoded from the
Agg buffer by :func:`png_bytes`.
"""

from __future__ import annotations

import io
import math
import struct
import threading
import zlib
from collections.abc import Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

# matplotlib is imported where a figure is made, not here: a fit that draws nothing (the service's
# workers, `hitchfit fit --no-plots`) writes its plot data without paying for matplotlib's import.
if TYPE_CHECKING:
    from matplotlib.figure import Figure

__all__ = [
    "DPI",
    "PLOT_FORMATS",
    "PixelColumns",
    "drawing",
    "figure_bytes",
    "grid",
    "mark_reusable",
    "new_figure",
    "pin_axis_labels",
    "pixel_columns",
    "png_bytes",
    "ready_to_save",
    "reused",
    "save_figure",
]

DPI = 110
SVG_HASH_SALT = "hitchfit"
"""Fixed salt for matplotlib's SVG element ids (random otherwise, which breaks reproducibility)."""


def new_figure(width_in: float, height_in: float) -> Figure:
    # No layout engine: constrained layout re-measured every text of the figure on each save
    # (half the time of a plot); the frames below put fixed margins, in inches, where the
    # labels go instead.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=DPI)
    FigureCanvasAgg(fig)
    return fig


def grid(fig: Figure, nrows: int = 1, ncols: int = 1, *, left_in: float = 0.85,
          right_in: float = 0.2, bottom_in: float = 0.55, top_in: float = 0.4,
          hgap_in: float = 0.0, wgap_in: float = 0.0, **kwargs):
    """``fig.subplots`` with margins and gaps given in inches (room for tick labels, axis
    labels and titles at the default 10 pt fonts)."""
    width_in, height_in = fig.get_size_inches()
    inner_w = width_in - left_in - right_in
    inner_h = height_in - bottom_in - top_in
    # subplots_adjust's spaces are fractions of the average axes width / height.
    axes_w = (inner_w - (ncols - 1) * wgap_in) / ncols
    axes_h = (inner_h - (nrows - 1) * hgap_in) / nrows
    gridspec_kw = {
        "left": left_in / width_in, "right": 1.0 - right_in / width_in,
        "bottom": bottom_in / height_in, "top": 1.0 - top_in / height_in,
        "wspace": wgap_in / axes_w if ncols > 1 else 0.0,
        "hspace": hgap_in / axes_h if nrows > 1 else 0.0,
    }
    height_ratios = kwargs.pop("height_ratios", None)
    if height_ratios is not None:
        gridspec_kw["height_ratios"] = height_ratios
    return fig.subplots(nrows, ncols, gridspec_kw=gridspec_kw, **kwargs)


YLABEL_FROM_LEFT_IN = 0.32
"""Where the (rotated) y labels of single-column figures end, from the figure's left edge."""
XLABEL_FROM_BOTTOM_IN = 0.24
"""Where the x labels of those figures begin, from the figure's bottom edge."""


def pin_axis_labels(fig: Figure, axes) -> None:
    """Axis labels at fixed distances from the figure's edges, within its margins.

    Matplotlib otherwise places each label from the extents of its tick labels, measured again
    on every draw (a tenth of a plot's time); pinned, the y labels of stacked panels also line
    up. The labels are pinned in inches from the figure's edges, so when
    :func:`_room_for_tick_labels` widens a margin they stay put and the tick labels move away
    from them.
    """
    from matplotlib.transforms import blended_transform_factory

    for ax in axes:
        ax.yaxis.set_label_coords(YLABEL_FROM_LEFT_IN, 0.5, transform=blended_transform_factory(
            fig.dpi_scale_trans, ax.transAxes))
        ax.xaxis.set_label_coords(0.5, XLABEL_FROM_BOTTOM_IN, transform=blended_transform_factory(
            ax.transAxes, fig.dpi_scale_trans))


Y_TICK_LABEL_ROOM_IN = 0.48
"""Room the margins of :func:`grid` (as used here) leave for y tick labels: "-1000" or
"79.25" at 10 pt. Wider labels make :func:`_room_for_tick_labels` widen the margin."""


def _widest_in(renderer, axis, labels: Sequence[str]) -> float:
    """Width (in) of the widest of ``labels`` in ``axis``'s tick label font (the two longest
    strings are measured: digits are of one width)."""
    ticks = axis.get_major_ticks(1)
    if not labels or not ticks:
        return 0.0
    prop = ticks[0].label1.get_fontproperties()
    widths = [renderer.get_text_width_height_descent(text, prop, ismath="$" in text)[0]
              for text in sorted(labels, key=len)[-2:]]
    return max(widths) / renderer.dpi


@contextmanager
def _room_for_tick_labels(fig: Figure, labels_of):
    """Widen the left margin and column gaps while y tick labels are wider than the room the
    fixed margins leave (:data:`Y_TICK_LABEL_ROOM_IN`); the usual figure is left as it is.

    ``labels_of(axis)`` gives the tick labels an axis will draw. Constrained layout did this
    for every figure at a high price; here it costs measuring the two longest labels.
    """
    if fig.get_layout_engine() is not None:  # the engine makes room itself
        yield
        return
    renderer = fig.canvas.get_renderer()
    width_in = fig.get_figwidth()
    grids: dict[int, list] = {}
    for ax in fig.axes:
        spec = ax.get_subplotspec() if ax.get_visible() else None
        if spec is None:
            continue
        excess = _widest_in(renderer, ax.yaxis, labels_of(ax.yaxis)) - Y_TICK_LABEL_ROOM_IN
        entry = grids.setdefault(id(spec.get_gridspec()), [spec.get_gridspec(), 0.0, 0.0, []])
        side = 1 if spec.colspan.start == 0 else 2  # the left margin, or a gap between columns
        entry[side] = max(entry[side], excess)
        entry[3].append(ax)
    saved = []
    for grid, left_excess, gap_excess, axes in grids.values():
        if left_excess <= 0 and gap_excess <= 0:
            continue
        params, ncols = grid.get_subplot_params(fig), grid.ncols
        axes_in = (params.right - params.left) * width_in / (ncols + params.wspace * (ncols - 1))
        left_in = params.left * width_in + max(left_excess, 0.0)
        gap_in = params.wspace * axes_in + max(gap_excess, 0.0)
        axes_in = (params.right * width_in - left_in - (ncols - 1) * gap_in) / ncols
        saved.append((grid, params.left, params.wspace,
                      [(ax, ax.get_position(original=True), ax.get_in_layout()) for ax in axes]))
        grid.update(left=left_in / width_in, wspace=gap_in / axes_in if ncols > 1 else 0.0)
        for ax in axes:  # GridSpec.update moves the axes of pyplot's figures only
            ax.set_position(ax.get_subplotspec().get_position(fig))
    try:
        yield
    finally:
        for grid, left, wspace, axes in saved:
            grid.update(left=left, wspace=wspace)
            for ax, position, in_layout in axes:
                ax.set_position(position)
                ax.set_in_layout(in_layout)


# -- drawing many samples -----------------------------------------------------------------------

class PixelColumns:
    """Envelope-preserving decimation of lines drawn over one x axis (min/max per column).

    The x range is cut into ``n_columns`` equal columns; a line keeps, in each column, its
    first and last samples and those where it is smallest and largest (the M4 scheme). The
    drawn line then covers, in every column, exactly the vertical span of the full line and
    joins its neighbours at the same points, so at ``n_columns`` or fewer pixels across
    nothing visible changes; peaks and spikes are never lost. At most four samples per column
    remain: the 1 kHz reference runs (12 001 samples) keep about 1 550 in a fit plot.

    Lines with fewer than ``4 * n_columns`` samples, non-finite values, or x not sorted are
    drawn in full.

    Parameters
    ----------
    x
        Sample positions along the x axis (time), shared by every line reduced.
    n_columns
        Columns across the plotted x range: the axes' width in pixels or more.
    """

    def __init__(self, x: np.ndarray, n_columns: int) -> None:
        self.x = np.asarray(x, dtype=float)
        n = self.x.shape[0]
        self.active = False
        if n_columns < 1 or n <= 4 * n_columns or self.x.ndim != 1:
            return
        x0, x1 = self.x[0], self.x[-1]
        if not (np.isfinite(x0) and np.isfinite(x1) and x1 > x0) or np.any(np.diff(self.x) < 0):
            return
        edges = x0 + (x1 - x0) * np.arange(n_columns) / n_columns
        starts = np.unique(np.searchsorted(self.x, edges, side="left"))
        self.starts = starts[starts < n]
        lengths = np.diff(np.append(self.starts, n))
        self.column = np.repeat(np.arange(self.starts.size), lengths)
        self.lasts = self.starts + lengths - 1
        self.active = True

    def _first_where(self, hit: np.ndarray) -> np.ndarray:
        idx = np.flatnonzero(hit)
        _, first = np.unique(self.column[idx], return_index=True)
        return idx[first]

    def reduce(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(x, y)`` of the samples to draw for the line ``y`` (same length as ``x``)."""
        y = np.asarray(y, dtype=float)
        if not self.active or y.shape != self.x.shape or not np.all(np.isfinite(y)):
            return self.x, y
        lo = np.minimum.reduceat(y, self.starts)
        hi = np.maximum.reduceat(y, self.starts)
        keep = np.unique(np.concatenate([
            self.starts, self.lasts,
            self._first_where(y == lo[self.column]), self._first_where(y == hi[self.column])]))
        return self.x[keep], y[keep]


def pixel_columns(fig: Figure, ax, x: np.ndarray) -> PixelColumns:
    """Decimation for lines over ``x`` drawn in ``ax``: one column per pixel of its width."""
    width_px = ax.get_position().width * fig.get_figwidth() * DPI
    return PixelColumns(x, math.ceil(width_px))


PNG_ZLIB_LEVEL = 1
"""zlib level of the PNGs: with the "up" filter, level 1 is a fifth of Pillow's time for
files about a tenth larger than its default (plots are mostly flat colour)."""


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(data, zlib.crc32(kind)) & 0xFFFFFFFF))


def png_bytes(rgba: np.ndarray, dpi: float = DPI) -> bytes:
    """A PNG of an ``(height, width, 4)`` uint8 image: RGB when fully opaque, else RGBA.

    Every row uses PNG's "up" filter (difference to the row above; computed in one numpy
    operation rather than Pillow's per-row adaptive choice, which took most of a plot's
    encoding time). The pixel density is recorded (pHYs), no text chunks: same pixels, same
    bytes.
    """
    img = np.ascontiguousarray(rgba, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 4:
        raise ValueError(f"expected an (height, width, 4) RGBA image, got shape {img.shape}")
    height, width = img.shape[:2]
    if np.all(img[:, :, 3] == 255):
        img, color_type = img[:, :, :3], 2
    else:
        color_type = 6
    rows = img.reshape(height, -1)
    filtered = np.empty((height, rows.shape[1] + 1), dtype=np.uint8)
    filtered[:, 0] = 2  # filter type "up"
    filtered[0, 1:] = rows[0]
    np.subtract(rows[1:], rows[:-1], out=filtered[1:, 1:])  # wraps modulo 256, as PNG wants
    per_metre = round(dpi / 0.0254)
    return (b"\x89PNG\r\n\x1a\n"
            + _png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, color_type, 0, 0, 0))
            + _png_chunk(b"pHYs", struct.pack(">IIB", per_metre, per_metre, 1))
            + _png_chunk(b"IDAT", zlib.compress(filtered, PNG_ZLIB_LEVEL))
            + _png_chunk(b"IEND", b""))


_REUSE_ATTR = "_hitchfit_reuse"


def reused(reuse: Figure | None, kind: str):
    """The axes of ``reuse`` with its data artists removed, if it is a ``kind`` figure of this
    module; else ``None``.

    Axes, ticks, labels and grid cost most of a figure's time (matplotlib builds every tick
    from scratch, and a new renderer measures every string again): a run of figures of one kind
    keeps them and only swaps the data. The data limits are reset, so the figure draws exactly
    as a new one would.
    """
    if reuse is None or getattr(reuse, _REUSE_ATTR, (None,))[0] != kind:
        return None
    axes = getattr(reuse, _REUSE_ATTR)[1]
    for ax in axes:
        for artist in [*ax.lines, *ax.patches, *ax.collections, *ax.texts]:
            artist.remove()
        if ax.get_legend() is not None:
            ax.get_legend().remove()
        ax.relim()
    return axes


def mark_reusable(fig: Figure, kind: str, axes) -> None:
    setattr(fig, _REUSE_ATTR, (kind, tuple(axes)))


@contextmanager
def _ticks_fixed(fig: Figure):
    """Every axis's tick positions and labels computed once, for both files of a figure.

    Matplotlib recomputes them (locator, then formatter) several times per draw; here they are
    computed from the final view limits and held in fixed locators and formatters (the offset
    text included) until the block ends, when the automatic ones come back. Same ticks, same
    labels, same bytes.
    """
    from matplotlib.ticker import FixedFormatter, FixedLocator, NullLocator

    saved: dict[int, tuple] = {}
    drawn: dict[int, list[str]] = {}  # id(axis) -> labels of its major ticks in view
    for ax in fig.axes:
        if not ax.get_visible():
            continue
        ax.get_xlim(), ax.get_ylim()  # autoscale now, as the draw would
        for axis in (ax.xaxis, ax.yaxis):
            # The minor positions leave out those on major ticks, as the draw does.
            for tick_kind, locs_of in ((axis.major, axis.get_majorticklocs),
                                       (axis.minor, axis.get_minorticklocs)):
                if isinstance(tick_kind.locator, NullLocator):
                    continue
                if id(tick_kind) not in saved:  # shared axes share their ticker
                    locs = np.asarray(locs_of())
                    formatter = FixedFormatter(tick_kind.formatter.format_ticks(locs))
                    formatter.set_offset_string(tick_kind.formatter.get_offset())
                    saved[id(tick_kind)] = (tick_kind, tick_kind.locator, tick_kind.formatter)
                    tick_kind.locator, tick_kind.formatter = FixedLocator(locs), formatter
                if tick_kind is axis.major:
                    lo, hi = sorted(axis.get_view_interval())
                    tol = (hi - lo) * 1e-10
                    drawn[id(axis)] = [
                        text for loc, text in zip(tick_kind.locator(), tick_kind.formatter.seq,
                                                  strict=True)
                        if lo - tol <= loc <= hi + tol]
    try:
        yield lambda axis: drawn.get(id(axis), [])
    finally:
        for tick_kind, locator, formatter in saved.values():
            tick_kind.locator, tick_kind.formatter = locator, formatter


@contextmanager
def ready_to_save(fig: Figure):
    """Ticks fixed and room made for their labels, as both files of ``fig`` are drawn."""
    with _ticks_fixed(fig) as labels_of, _room_for_tick_labels(fig, labels_of):
        yield


PLOT_FORMATS = ("png", "svg")
"""The file formats a figure can be written in."""

_DRAWING = threading.RLock()


@contextmanager
def drawing():
    """Held while a figure is built and saved, so that threads take turns.

    Figures have canvases of their own, but matplotlib keeps some state per process: one
    parser for math text (the ``10^4`` tick labels of a log scale), which two threads parsing
    at once break (``ParseException``), and the SVG id salt in the global rcParams, which
    :func:`figure_bytes` sets and puts back (four threads drawing 40 log-scale figures without
    it: 14 failed). Most of a draw is Python holding the GIL, so taking turns costs threads
    little throughput. Re-entrant; uncontended (the command line) it costs nothing measurable.
    """
    with _DRAWING:
        yield


def figure_bytes(fig: Figure, formats: Sequence[str] = PLOT_FORMATS) -> dict[str, bytes]:
    """The files of ``fig`` in ``formats`` (of :data:`PLOT_FORMATS`), as format -> bytes.

    One Agg draw gives the PNG (encoded by :func:`png_bytes`), one SVG draw the SVG; the tick
    positions and labels and the decimated data are shared by the two. Only the formats asked
    for are drawn. From several threads, build and save each figure under :func:`drawing`.
    """
    import matplotlib
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    unknown = [f for f in formats if f not in PLOT_FORMATS]
    if unknown:
        raise ValueError(f"unknown plot format(s) {', '.join(map(repr, unknown))}; expected "
                         f"{' or '.join(PLOT_FORMATS)}")
    if not isinstance(fig.canvas, FigureCanvasAgg):
        FigureCanvasAgg(fig)
    fig.set_dpi(DPI)
    out: dict[str, bytes] = {}
    with ready_to_save(fig):
        if "png" in formats:
            fig.canvas.draw()
            out["png"] = png_bytes(np.asarray(fig.canvas.buffer_rgba()), DPI)
        if "svg" in formats:
            buf = io.BytesIO()
            with matplotlib.rc_context({"svg.hashsalt": SVG_HASH_SALT}):
                fig.savefig(buf, format="svg", metadata={"Date": None})
            out["svg"] = buf.getvalue()
    return {f: out[f] for f in formats}


def save_figure(fig: Figure, out_dir: str | Path, name: str,
                formats: Sequence[str] = PLOT_FORMATS) -> tuple[Path, ...]:
    """Write ``fig`` as ``<out_dir>/<name>.<format>`` for each of ``formats`` (default PNG and
    SVG); returns the paths in the order of ``formats``. See :func:`figure_bytes`."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for fmt, content in figure_bytes(fig, formats).items():
        path = out / f"{name}.{fmt}"
        path.write_bytes(content)
        paths.append(path)
    return tuple(paths)
