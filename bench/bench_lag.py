"""The lagged model's fit before and after its fast normal equations, from the command line.

Generates nine runs with ``hitchfit generate`` (VS files) at 40 Hz and at 1 kHz, then times, side
by side in one run, ``hitchfit fit DIR --out OUT --no-plots`` of:

========================================  ====================================================
row                                       what runs
========================================  ====================================================
velocity, 40 Hz (the reference row)       ``--model velocity``
lagged, 40 Hz, fast                       ``--model lagged`` (the default: normal equations from
                                          the runs' statistics, ``model/lag_statistics.py``)
lagged, 40 Hz, convolution                the same with every simulator built ``exact=True``
                                          (every column convolved with every particle's kernel:
                                          the code before the fast path)
lagged, 1 kHz, fast                       ``--model lagged``
lagged, 1 kHz, convolution                (minutes: ``--quick`` leaves it out)
========================================  ====================================================

Each row prints its wall time, the CPU time of the process (user + system; the machine is
shared, so wall times carry other jobs' load and CPU times are the steadier figure) and both
ratios to the reference row, plus the lagged fits' cost of each load case, which the fast and
the convolution rows must share. One BLAS thread.

A second table gives, for one 20 t load case (three speeds) simulated at 40 Hz, 200 Hz, 1 kHz
and 2 kHz, the CPU time of one swarm evaluation of the separable objective (40 particles,
best of several repeats; the same positions at every rate: spread over the search box, and
gathered near the optimum as a converged swarm is) by the fast normal equations and by the
convolution, and the polish from the same start by variable projection
(``optim.polish.profiled_polish``) and by least squares on the full residual
(``optim.polish.polish``), with their costs: the fast path's cost per evaluation must not grow
with the samples, and the variable projection must end no higher.

Run: ``.venv/bin/python bench/bench_lag.py [--quick] [--keep DIR]``

Measured with that command on the shared two-core machine (load average about 2.5; the
variable-projection polish of ``optim/polish.py`` in the fast rows, the full-residual polish in
the convolution rows)::

    fit                           wall s   ratio     CPU s   ratio  cost per load case (N)
    velocity, 40 Hz                 0.80    1.00      0.79    1.00
    lagged, 40 Hz, fast             1.94    2.41      1.89    2.40  2238.048021, 3132.131365, 3256.214386
    lagged, 40 Hz, convolution      8.00    9.95      7.77    9.89  2238.048021, 3132.131365, 3256.214386
    lagged, 1 kHz, fast             4.24    5.27      3.17    4.04  2248.456283, 3220.199102, 3385.863958
    lagged, 1 kHz, convolution    363.56  452.41    271.53  345.62  2248.456283, 3220.199102, 3385.863958

    per evaluation of 40 particles (CPU ms) and polish (CPU s), one 20 t load case, window 0..9 s:
       rate   samples  fast, spread  fast, near  conv., near  VP polish  full polish  cost VP - full (N)
       40 Hz      1083          1.06        0.79         8.66      0.015        0.020  +5.564e-09
      200 Hz      5403          1.27        0.95        28.81      0.013        0.260  -7.879e-09
     1000 Hz     27003          1.46        0.99       157.21      0.020        0.732  -6.257e-09
     2000 Hz     54003          1.20        0.99       285.64      0.032        1.394  -5.500e-09
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

HITCHFIT = [str(Path(sys.executable).with_name("hitchfit"))]
# The command line with every LoadCaseSimulator built exact=True: the convolution path.
EXACT = [sys.executable, "-c",
         "import sys, model.simulate as s; s.LoadCaseSimulator.__init__.__kwdefaults__['exact'] = True; "
         "from app.cli import main; sys.exit(main(sys.argv[1:]))"]


def _run(command: list[str]) -> tuple[float, float]:
    """(wall s, CPU s of the child) of one command."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(command)} failed ({proc.returncode}):\n{proc.stderr}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu


def _cpu_per_call(fn, *args, repeats: int = 5, min_s: float = 0.2) -> float:
    """Best CPU seconds per call of ``fn(*args)`` over ``repeats`` rounds of at least
    ``min_s`` each."""
    fn(*args)
    best = float("inf")
    for _ in range(repeats):
        n, t0 = 0, time.process_time()
        while True:
            fn(*args)
            n += 1
            if time.process_time() - t0 >= min_s:
                break
        best = min(best, (time.process_time() - t0) / n)
    return best


def _per_rate(quick: bool) -> None:
    """The swarm's cost per evaluation and the polish against the sample rate (see the module
    docstring); the convolution's evaluation only up to 200 Hz with ``quick``."""
    import numpy as np

    from model.hitch import get_model
    from model.reference import simulate_braking
    from model.run import build_run
    from model.simulate import LoadCaseSimulator
    from optim import pso
    from optim.objective import ParameterLayout, SeparableObjective, SimulatorObjective
    from optim.polish import polish, profiled_polish

    model = get_model("lagged")
    layout = ParameterLayout.build(model)
    rng = np.random.default_rng(7)
    print("\nper evaluation of 40 particles (CPU ms) and polish (CPU s), one 20 t load case, "
          "window 0..9 s:")
    print(f"{'rate':>7}  {'samples':>8}  {'fast, spread':>12}  {'fast, near':>10}  "
          f"{'conv., near':>11}  {'VP polish':>9}  {'full polish':>11}  cost VP - full (N)")
    for hz in (40, 200, 1000, 2000):
        raws = simulate_braking([(20000.0, v) for v in (60.0, 80.0, 100.0)], interval_s=1.0 / hz)
        runs = [build_run(r) for r in raws]
        sim = LoadCaseSimulator(model, runs, window_s=(0.0, 9.0))
        sep = SeparableObjective(model, sim, layout)
        lo, hi = model.nonlinear_bounds(runs)
        spread = np.column_stack([rng.uniform(lo[0], hi[0], 40), rng.uniform(lo[1], hi[1], 40)])
        u = np.linspace(0.0, 1.0, 25)
        grid = np.array([(hi[0] * a * a, lo[1] * (hi[1] / lo[1]) ** b) for a in u for b in u])
        best = grid[int(np.argmin(sep(grid)))]
        near = best * (1.0 + 0.05 * rng.standard_normal((40, 2)))
        near[:, 0] = np.clip(near[:, 0], 0.0, hi[0])
        near[:, 1] = np.clip(near[:, 1], lo[1], hi[1])
        fast_spread = _cpu_per_call(sep, spread)
        fast_near = _cpu_per_call(sep, near)
        conv = ""
        if not quick or hz <= 200:
            exact = SeparableObjective(model, LoadCaseSimulator(model, runs, window_s=(0.0, 9.0),
                                                                exact=True), layout)
            conv = f"{_cpu_per_call(exact, near, repeats=2) * 1e3:11.2f}"
        evaluator = SimulatorObjective(model, sim, layout)
        blo, bhi = model.default_bounds(runs)
        start = sep.assemble(best[None, :])[0]
        bounded = np.isin(layout.free, model.nonlinear_index)
        log = bounded & pso.log_scaled(blo, bhi)[layout.free]
        t0 = time.process_time()
        vp = profiled_polish(sep, evaluator, start, blo, bhi, log=log)
        t_vp = time.process_time() - t0
        t0 = time.process_time()
        full = polish(evaluator, start, blo, bhi, bounded=bounded, log=log)
        t_full = time.process_time() - t0
        print(f"{hz:>5} Hz  {sim.n_windowed:8d}  {fast_spread * 1e3:12.2f}  {fast_near * 1e3:10.2f}"
              f"  {conv:>11}  {t_vp:9.3f}  {t_full:11.3f}  {vp.cost_rms_N - full.cost_rms_N:+.3e}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true",
                        help="leave out the 1 kHz convolution row (minutes)")
    parser.add_argument("--keep", type=Path, help="generate into and keep this directory")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="hitchfit-bench-lag-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        dirs = {}
        for label, interval in (("40 Hz", "0.025"), ("1 kHz", "0.001")):
            dirs[label] = work / label.replace(" ", "")
            if not dirs[label].is_dir():
                _run(HITCHFIT + ["generate", str(dirs[label]), "--format", "vs",
                                 "--interval", interval])
        rows: list[tuple[str, float, float, list[float]]] = []

        def fit(label: str, rate: str, model: str, exact: bool = False) -> None:
            out = work / f"out-{len(rows)}"
            command = (EXACT if exact else HITCHFIT) + [
                "fit", str(dirs[rate]), "--out", str(out), "--no-plots", "--quiet",
                "--model", model]
            wall, cpu = _run(command)
            report = json.loads((out / "report.json").read_text())
            costs = [lc["cost_rms_N"] for lc in report["load_cases"]]
            rows.append((label, wall, cpu, costs))
            print(f"  {label}: {wall:.2f} s wall, {cpu:.2f} s CPU", flush=True)

        fit("velocity, 40 Hz", "40 Hz", "velocity")
        fit("lagged, 40 Hz, fast", "40 Hz", "lagged")
        fit("lagged, 40 Hz, convolution", "40 Hz", "lagged", exact=True)
        fit("lagged, 1 kHz, fast", "1 kHz", "lagged")
        if not args.quick:
            fit("lagged, 1 kHz, convolution", "1 kHz", "lagged", exact=True)

        _, ref_wall, ref_cpu, _ = rows[0]
        width = max(len(r[0]) for r in rows)
        print(f"\n{'fit':<{width}}  {'wall s':>8}  {'ratio':>6}  {'CPU s':>8}  {'ratio':>6}  "
              "cost per load case (N)")
        for label, wall, cpu, costs in rows:
            cost = ", ".join(f"{c:.6f}" for c in costs) if "lagged" in label else ""
            print(f"{label:<{width}}  {wall:8.2f}  {wall / ref_wall:6.2f}  {cpu:8.2f}  "
                  f"{cpu / ref_cpu:6.2f}  {cost}")
        _per_rate(args.quick)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
