"""Report writing: ``optim.report.write_report`` for the nine reference runs, plots against the rest.

Nine runs (10/20/30 t x 60/80/100 km/h) from ``model.reference.simulate_braking`` at 40 Hz
(TruckSim's 0.025 s) and at 1 kHz, each fitted with ``optim.fit.fit_runs`` defaults; then the
report (report.json/.md/.html, runs.csv, 23 plots as PNG and SVG) is written with the current
``optim.plots`` and with the one before the speed-up (``optim/plots.py`` at commit
:data:`OLD_PLOTS_COMMIT`, read from git and swapped in for the measurement only; everything
else is today's code). Printed side by side: total time, time inside the plot writers, the rest,
and the ratio new/old; then the files' sizes and how many points a 1 kHz line keeps.

Times are the best of ``--repeat`` rounds of wall time (the machine is shared: expect noise).
Without git (or without that commit) the old side is left out and the numbers measured when the
speed-up was made are quoted instead.

Run: ``.venv/bin/python bench/bench_report.py [--repeat 2] [--threads N]``
"""

from __future__ import annotations

from _benchutil import limit_blas_threads

limit_blas_threads()

import argparse  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from collections.abc import Iterator  # noqa: E402
from contextlib import contextmanager  # noqa: E402
from pathlib import Path  # noqa: E402

import matplotlib  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

import optim  # noqa: E402
import optim.analysis_report  # noqa: E402
import optim.figures  # noqa: E402
import optim.plots as new_plots  # noqa: E402
import optim.report  # noqa: E402
from model.reference import DEFAULT_PAYLOADS_KG, DEFAULT_SPEEDS_KMH, simulate_braking  # noqa: E402
from model.run import build_run  # noqa: E402
from optim.fit import fit_runs  # noqa: E402
from optim.report import write_report  # noqa: E402

OLD_PLOTS_COMMIT = "f94bc2ad0d63dd4de0adfdb6672459679826df7a"
"""The last commit whose ``optim/plots.py`` predates the speed-up (constrained layout, Pillow
PNGs, a new figure per plot, every sample drawn)."""

QUOTED_BEFORE_S = {"40 Hz": (7.61, 7.60, 0.016), "1 kHz": (8.16, 8.12, 0.041)}
"""(total, plots, rest) in s of the old code, measured on the 2-core development machine when
the speed-up was made; printed when git cannot give the old module."""

REPO = Path(__file__).resolve().parents[1]
RATES = (("40 Hz", 0.025), ("1 kHz", 0.001))


def old_plots_module() -> types.ModuleType | None:
    """``optim/plots.py`` as of :data:`OLD_PLOTS_COMMIT`, as a module (not registered)."""
    try:
        source = subprocess.run(
            ["git", "-C", str(REPO), "show", f"{OLD_PLOTS_COMMIT}:optim/plots.py"],
            capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    module = types.ModuleType("optim.plots")
    module.__file__ = f"<optim/plots.py at {OLD_PLOTS_COMMIT[:7]}>"
    exec(compile(source, module.__file__, "exec"), module.__dict__)  # noqa: S102 - our own file
    return module


class _OldPlotData:
    """What today's ``write_report`` asks of ``optim.plots.plot_data``, for the old module: the
    old writers draw everything when ``write_plots`` is called."""

    def __init__(self, module, report, runs, analysis):
        self.module, self.report, self.runs, self.analysis = module, report, runs, analysis
        self.names: list[str] = []


def _with_todays_interface(module: types.ModuleType) -> None:
    """Give the old module the ``plot_data``/``write_plots`` that ``write_report`` calls now."""
    if hasattr(module, "write_plots"):
        return

    def plot_data(report=None, runs=(), analysis=None):
        return _OldPlotData(module, report, runs, analysis)

    def write_plots(data, out_dir, formats=("png", "svg")):
        written = {}
        if data.report is not None and (data.runs or data.report.load_cases):
            written.update(module.write_fit_plots(data.report, data.runs, out_dir))
        if data.analysis is not None:
            written.update(module.write_analysis_plots(data.analysis, out_dir))
        data.names = list(written)
        return written

    module.plot_data, module.write_plots, module.PLOT_FORMATS = plot_data, write_plots, ("png", "svg")


@contextmanager
def plots_as(module: types.ModuleType, clock: list[float]) -> Iterator[None]:
    """``module`` serves as ``optim.plots`` (also where the report modules bound it on import),
    its plot writer timed into ``clock[0]``."""
    _with_todays_interface(module)
    writers = {name: getattr(module, name) for name in ("write_plots",)}

    def timed(fn):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                clock[0] += time.perf_counter() - t0
        return wrapper

    for name, fn in writers.items():
        setattr(module, name, timed(fn))
    saved = sys.modules["optim.plots"]
    users = (optim.report, optim.analysis_report)
    sys.modules["optim.plots"] = optim.plots = module
    for user in users:
        user.plotting = module
    try:
        yield
    finally:
        sys.modules["optim.plots"] = optim.plots = saved
        for user in users:
            user.plotting = saved
        for name, fn in writers.items():
            setattr(module, name, fn)


def time_report(module, report, runs, repeat: int, scratch: Path) -> tuple:
    """Best (total, plots, rest) of ``repeat`` write_report calls into ``scratch``, and
    :func:`sizes` of the last call's files."""
    best = (float("inf"), 0.0, 0.0)
    written: dict = {}
    for i in range(max(1, repeat)):
        out = scratch / f"round-{i}"
        shutil.rmtree(out, ignore_errors=True)
        clock = [0.0]
        with plots_as(module, clock):
            t0 = time.perf_counter()
            written = write_report(report, runs, out)
            total = time.perf_counter() - t0
        if total < best[0]:
            best = (total, clock[0], total - clock[0])
    return (*best, sizes(written))


@contextmanager
def phase_clock(phases: dict[str, float]) -> Iterator[None]:
    """Add the time spent in Agg draws, PNG encoding and SVG saves into ``phases``."""
    targets = [(FigureCanvasAgg, "draw", "Agg draw"), (optim.figures, "png_bytes", "PNG encode"),
               (Figure, "savefig", "SVG save")]
    originals = [(owner, name, getattr(owner, name)) for owner, name, _ in targets]

    def timed(fn, phase):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                phases[phase] = phases.get(phase, 0.0) + time.perf_counter() - t0
        return wrapper

    for (owner, name, phase), (_, _, fn) in zip(targets, originals, strict=True):
        setattr(owner, name, timed(fn, phase))
    try:
        yield
    finally:
        for owner, name, fn in originals:
            setattr(owner, name, fn)


def sizes(written: dict) -> tuple[int, int, int]:
    """Number of plots, bytes of their PNGs, bytes of their SVGs."""
    pngs = [p for k, p in written.items() if k.endswith(".png")]
    svgs = [p for k, p in written.items() if k.endswith(".svg")]
    return len(pngs), sum(p.stat().st_size for p in pngs), sum(p.stat().st_size for p in svgs)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2, help="rounds per measurement (best is kept)")
    parser.add_argument("--threads", default="1", help="BLAS threads (set before numpy loads)")
    args = parser.parse_args(argv)

    old = old_plots_module()
    cases = [(p, s) for p in DEFAULT_PAYLOADS_KG for s in DEFAULT_SPEEDS_KMH]
    results = []
    with tempfile.TemporaryDirectory(prefix="bench_report-") as tmp:
        scratch = Path(tmp)
        for label, interval_s in RATES:
            runs = [build_run(raw) for raw in simulate_braking(cases, interval_s=interval_s)]
            report = fit_runs(runs)
            if not results:  # warm-up: imports, font cache, first figures
                for module in (new_plots, old) if old else (new_plots,):
                    time_report(module, report, runs, 1, scratch / "warm")
            new = time_report(new_plots, report, runs, args.repeat, scratch / label / "new")
            before = (time_report(old, report, runs, args.repeat, scratch / label / "old") if old
                      else (*QUOTED_BEFORE_S[label], None))
            phases: dict[str, float] = {}
            clock = [0.0]
            with plots_as(new_plots, clock), phase_clock(phases):
                write_report(report, runs, scratch / label / "phases")
            phases["figures, data, files"] = clock[0] - sum(phases.values())
            lines = [line for line in
                     new_plots.fit_figure(runs[0].time_s, runs[0].hitch_fx_N, runs[0].hitch_fx_N)
                     .axes[0].get_lines()]
            results.append((label, runs[0].n_samples, before, new, len(lines[0].get_xdata()),
                            phases))

    source = (f"optim/plots.py at {OLD_PLOTS_COMMIT[:7]} (from git)" if old
              else "quoted: measured when the speed-up was made (git not available)")
    print(f"write_report, nine reference runs, fit_runs defaults; matplotlib "
          f"{matplotlib.__version__}, {new_plots.DPI} dpi; best of {args.repeat}, wall time")
    print(f"old: {source}; new: this tree\n")
    head = (f"{'rate':6s} {'samples':>7s} | {'old total':>9s} {'plots':>6s} {'rest':>6s} | "
            f"{'new total':>9s} {'plots':>6s} {'rest':>6s} | {'new/old total':>13s} {'plots':>6s}")
    print(head)
    print("-" * len(head))
    for label, n, (ot, op, orest, _), (nt, np_, nrest, _), _, _ in results:
        print(f"{label:6s} {n:7d} | {ot:8.2f}s {op:5.2f}s {orest:5.2f}s | {nt:8.2f}s {np_:5.2f}s "
              f"{nrest:5.2f}s | {nt / ot:13.2f} {np_ / op:6.2f}")
    print()
    for label, n, before, new, kept, _ in results:
        count, png_new, svg_new = new[3]
        text = f"{label}: {count} plots, new PNG {png_new / 1e6:.2f} MB + SVG {svg_new / 1e6:.2f} MB"
        if before[3] is not None:
            _, png_old, svg_old = before[3]
            text += f" (old {png_old / 1e6:.2f} + {svg_old / 1e6:.2f} MB)"
        print(text + f"; a run's measured F_xh line draws {kept} of {n} samples")
    print("\nwhere the new plots' time goes (one more round, s):")
    for label, *_, phases in results:
        print(f"  {label:6s} " + ", ".join(f"{k} {v:.2f}" for k, v in phases.items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
