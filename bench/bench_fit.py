"""Fitting: time of a default fit of nine runs, where the time goes, and what the swarm finds.

Nine runs (10/20/30 t x 60/80/100 km/h) from ``model.reference.simulate_braking`` when that module
is present (else ``model.hitch_naive.synthetic_braking_run``; the header says which), at 40 Hz and
at 1 kHz. Printed, in one run:

1. Default fits (``velocity``, 3 load cases, ``legacy`` comparison, leave-one-speed-out
   cross-validation): wall time, the time inside the swarms split into the objective and
   pyswarms' bookkeeping (velocity/position updates, boundary handling, personal/global bests),
   and the rest (simulators, oracle, polish, metrics).
2. The same fits with a plain particle-by-particle objective (``model.hitch_naive``'s residual
   RMS, one particle at a time, no sufficient statistics) in place of the vectorised one, and the
   ratio. At 1 kHz the plain side is timed on the primary fit only (no comparison, no
   cross-validation) unless ``--full-plain``; the table says so.
3. The oracle gap per load case: PSO best (before polish) against the least-squares optimum, in
   the whitened search space (default) and in the plain box space.
4. Nonlinear models (``lagged``; ``velocity`` with the load-transfer F_zh): the separable search
   against the full search, same budget: cost reached, gap to the better of the two, time; then
   ``lagged`` against ``velocity`` per load case (cost, the lag's delay ``tau`` with its standard
   error, ``zeta``, the derived natural frequency, which parameters were searched in log space).
5. A Table-3-style table of the reference fit over the 9 s after brake onset next to the thesis's
   numbers.

Times are single runs on one BLAS thread (the machine is shared: expect a few percent of noise).

Run: ``.venv/bin/python bench/bench_fit.py [--full-plain] [--threads N]``
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path


def _threads_from_argv() -> str:
    # BLAS reads its thread count when numpy is imported, so this must run first.
    if "--threads" in sys.argv[1:-1]:
        return sys.argv[sys.argv.index("--threads") + 1]
    return "1"


for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = _threads_from_argv()

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import optim.fit as fit_mod  # noqa: E402
import optim.pso as pso_mod  # noqa: E402
from model.hitch_naive import naive_residual_rms, synthetic_braking_run  # noqa: E402
from model.run import build_run  # noqa: E402
from optim.fit import FitOptions, fit_runs  # noqa: E402
from optim.objective import DEFAULT_NONLINEAR_METHOD, LinearObjective  # noqa: E402

PAYLOADS_KG = (10_000, 20_000, 30_000)
SPEEDS_KMH = (60, 80, 100)

THESIS_TABLE3 = {  # run: (proposed model RMS, TruckSim RMS, "percentage error"), N and %
    "BR10060": (3.232e4, 3.232e4, 0.0027), "BR10080": (4.028e4, 4.027e4, 0.0053),
    "BR10100": (4.558e4, 4.558e4, 0.0076), "BR20060": (4.306e4, 4.123e4, 4.245),
    "BR20080": (5.62e4, 5.524e4, 1.718), "BR20100": (6.318e4, 6.227e4, 1.431),
    "BR30060": (4.883e4, 4.429e4, 9.3), "BR30080": (7.511e4, 6.894e4, 8.213),
    "BR30100": (8.706e4, 8.044e4, 7.601),
}


def nine_runs(interval_s: float) -> tuple[list, str]:
    cases = [(p, v) for p in PAYLOADS_KG for v in SPEEDS_KMH]
    try:
        from model.reference import simulate_braking
    except ImportError:
        runs = [synthetic_braking_run(f"BR{p // 1000:02d}{v:03d}", payload_kg=p, speed_kmh=v,
                                      rate_hz=1.0 / interval_s, seed=i)
                for i, (p, v) in enumerate(cases)]
        return runs, "model.hitch_naive.synthetic_braking_run (model.reference not importable)"
    raws = simulate_braking(cases, interval_s=interval_s)
    return [build_run(r) for r in raws], "model.reference.simulate_braking (12-DOF reference)"


class SwarmClock:
    """Wraps optim.pso.minimize to add up every swarm's wall time and objective time."""

    def __init__(self) -> None:
        self.swarm_s = 0.0
        self.objective_s = 0.0
        self.iterations = 0
        self.swarms = 0
        self._inner = pso_mod.minimize

    def __enter__(self):
        def timed(*args, **kwargs):
            r = self._inner(*args, **kwargs)
            self.swarm_s += r.elapsed_s
            self.objective_s += r.objective_s
            self.iterations += sum(r.iterations)
            self.swarms += 1
            return r

        pso_mod.minimize = timed
        return self

    def __exit__(self, *exc) -> None:
        pso_mod.minimize = self._inner


class PlainObjective(LinearObjective):
    """The same cost, one particle at a time through the plain reference implementation."""

    mode = "plain"

    def __call__(self, theta_free: np.ndarray) -> np.ndarray:
        theta = self.layout.full(np.atleast_2d(theta_free))
        w = dict(zip(self.sim.run_names, self.sim.run_weights, strict=True))
        return naive_residual_rms(self.model, theta, self.sim.runs, window_s=self.sim.window_s,
                                  weights=w)


def plain_objectives():
    """Context: fit_runs builds PlainObjective where it would build the vectorised one."""

    class _Ctx:
        def __enter__(self):
            self._inner = fit_mod.make_objective

            def make(model, sim, layout, method="auto"):
                obj = self._inner(model, sim, layout, method)
                if isinstance(obj, LinearObjective):
                    return PlainObjective(model, sim, layout)
                return obj

            fit_mod.make_objective = make
            return self

        def __exit__(self, *exc):
            fit_mod.make_objective = self._inner

    return _Ctx()


def timed_fit(runs, options: FitOptions, *, plain: bool = False):
    with SwarmClock() as clock:
        t0 = time.perf_counter()
        if plain:
            with plain_objectives():
                report = fit_runs(runs, options)
        else:
            report = fit_runs(runs, options)
        wall = time.perf_counter() - t0
    return report, wall, clock


def section(title: str) -> None:
    print(f"\n== {title} ==")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full-plain", action="store_true",
                    help="time the plain objective on the full default fit at 1 kHz too (slow)")
    ap.add_argument("--threads", default="1", help="BLAS threads (read before numpy loads)")
    args = ap.parse_args(argv)

    data = {}
    for label, interval in (("40 Hz", 0.025), ("1 kHz", 0.001)):
        t0 = time.perf_counter()
        runs, source = nine_runs(interval)
        data[label] = runs
        print(f"{label}: nine runs of {runs[0].n_samples} samples from {source} "
              f"({time.perf_counter() - t0:.1f} s to make)")

    section("1-2. default fit of nine runs (velocity, legacy comparison, cross-validation)")
    print(f"{'rate':6} {'objective':10} {'fit':8} {'wall s':>8} {'swarms':>6} {'iters':>6} "
          f"{'in swarm s':>10} {'objective s':>11} {'bookkeep s':>10} {'bookkeep %':>10} "
          f"{'rest s':>7}")
    rows = {}
    defaults = FitOptions()
    primary_only = FitOptions(compare=(), cross_validate=False)
    plan = [("40 Hz", "default", defaults, False), ("40 Hz", "default", defaults, True),
            ("1 kHz", "default", defaults, False)]
    plan.append(("1 kHz", "default", defaults, True) if args.full_plain else
                ("1 kHz", "primary", primary_only, True))
    if not args.full_plain:
        plan.append(("1 kHz", "primary", primary_only, False))
    reports = {}
    for label, kind, options, plain in plan:
        rep, wall, clock = timed_fit(data[label], options, plain=plain)
        name = "plain" if plain else "vectorised"
        rows[(label, kind, name)] = wall
        reports[(label, kind, name)] = rep
        book = clock.swarm_s - clock.objective_s
        print(f"{label:6} {name:10} {kind:8} {wall:8.2f} {clock.swarms:6d} {clock.iterations:6d} "
              f"{clock.swarm_s:10.2f} {clock.objective_s:11.3f} {book:10.2f} "
              f"{100 * book / max(clock.swarm_s, 1e-12):9.1f}% {wall - clock.swarm_s:7.2f}")
    print("\nplain / vectorised wall-time ratio:")
    for (label, kind, name), wall in rows.items():
        if name == "plain":
            print(f"  {label} {kind} fit: {wall / rows[(label, kind, 'vectorised')]:.1f}x "
                  f"({wall:.2f} s against {rows[(label, kind, 'vectorised')]:.2f} s)")
    for key in rows:
        if key[2] == "plain":
            a, b = reports[key], reports[(key[0], key[1], "vectorised")]
            same = max(abs(x.cost_rms_N - y.cost_rms_N) / y.cost_rms_N
                       for x, y in zip(a.load_cases, b.load_cases, strict=True))
            print(f"  {key[0]} {key[1]}: largest relative cost difference plain vs vectorised "
                  f"{same:.1e}")

    section("3. oracle gap per load case (PSO best before polish vs least squares)")
    print(f"{'rate':6} {'space':9} {'payload kg':>10} {'oracle N':>10} {'PSO N':>12} "
          f"{'gap %':>10} {'iters/restart':>15} {'restart spread N':>16}")
    for label in ("40 Hz", "1 kHz"):
        for space in ("whitened", "box"):
            rep = (reports[(label, "default", "vectorised")] if space == "whitened" else
                   fit_runs(data[label], FitOptions(compare=(), cross_validate=False,
                                                    search_space="box")))
            for lc in rep.load_cases:
                print(f"{label:6} {space:9} {lc.payload_kg:10.0f} {lc.oracle_cost_rms_N:10.2f} "
                      f"{lc.pso_cost_rms_N:12.2f} {lc.pso_oracle_gap_pct:10.2e} "
                      f"{'/'.join(map(str, lc.pso.iterations_per_restart)):>15} "
                      f"{lc.pso.spread_cost_rms_N:16.3g}")

    section("4. nonlinear models at 40 Hz: separable vs full search (defaults otherwise)")
    print(f"{'model':34} {'method':10} {'payload kg':>10} {'PSO N':>10} {'polished N':>11} "
          f"{'PSO gap %':>10} {'iters':>6} {'time s':>7}")
    winners = []
    lagged_reports = {}
    for name, mopts in (("lagged", {}), ("velocity", {"fz_source": "load-transfer"}),
                        ("lagged", {"fz_source": "load-transfer"})):
        label = name + ("" if not mopts else " (F_zh load-transfer, K2)")
        results = {}
        if name == "lagged" and not mopts:
            lagged_reports = results
        for method in ("separable", "full"):
            options = FitOptions(model=name, model_options=mopts, method=method, compare=(),
                                 cross_validate=False)
            t0 = time.perf_counter()
            rep = fit_runs(data["40 Hz"], options)
            results[method] = (rep, time.perf_counter() - t0)
        for i in range(len(PAYLOADS_KG)):
            best = min(results[m][0].load_cases[i].pso_cost_rms_N for m in results)
            for method, (rep, elapsed) in results.items():
                lc = rep.load_cases[i]
                gap = (lc.pso_cost_rms_N - best) / best * 100
                print(f"{label:34} {method:10} {lc.payload_kg:10.0f} {lc.pso_cost_rms_N:10.2f} "
                      f"{lc.cost_rms_N:11.2f} {gap:10.2e} {lc.pso.iterations_run:6d} "
                      f"{elapsed / len(PAYLOADS_KG):7.2f}")
            winners.append(min(results, key=lambda m: results[m][0].load_cases[i].pso_cost_rms_N))
    print(f"lower PSO cost: separable {winners.count('separable')} of {len(winners)} load cases, "
          f"full {winners.count('full')}; default for nonlinear models: "
          f"{DEFAULT_NONLINEAR_METHOD}")

    section("4b. lagged against velocity at 40 Hz (defaults; the lag by its delay tau from 0)")
    velocity_rep = reports[("40 Hz", "default", "vectorised")]
    lagged_rep = lagged_reports[DEFAULT_NONLINEAR_METHOD][0]
    print(f"{'payload kg':>10} {'velocity N':>11} {'lagged N':>10} {'lag gain %':>10} "
          f"{'tau ms':>14} {'zeta':>6} {'wn rad/s':>9} {'log-scaled':>11}")
    for v, lg in zip(velocity_rep.load_cases, lagged_rep.load_cases, strict=True):
        se = lg.std_errors.get("tau")
        delay = (f"{1e3 * lg.parameters['tau']:.3g} ± {1e3 * se:.2g}" if se is not None
                 else f"{1e3 * lg.parameters['tau']:.3g}")
        wn = lg.derived.get("wn", {}).get("value")
        print(f"{v.payload_kg:10.0f} {v.cost_rms_N:11.2f} {lg.cost_rms_N:10.2f} "
              f"{100 * (v.cost_rms_N - lg.cost_rms_N) / v.cost_rms_N:10.2f} "
              f"{delay:>14} {lg.parameters['zeta']:6.3g} "
              f"{wn if wn is not None else float('inf'):9.4g} {','.join(lg.pso.log_scaled):>11}")

    section("5. Table-3-style: velocity fit over the 9 s after brake onset (40 Hz) vs the thesis")
    rep = fit_runs(data["40 Hz"], FitOptions(window_s=(0.0, 9.0), compare=(), cross_validate=False))
    print(f"{'run':8} {'RMS model N':>12} {'RMS ref N':>10} {'thesis %':>9} {'NRMSE %':>8} "
          f"{'R^2':>7} {'max|e| N':>9} | {'thesis model':>12} {'TruckSim':>9} {'thesis %':>9}")
    for lc in rep.load_cases:
        for p in lc.per_run:
            t = THESIS_TABLE3.get(p.name, (float("nan"),) * 3)
            print(f"{p.name:8} {p.rms_model_N:12.4g} {p.rms_reference_N:10.4g} "
                  f"{p.rms_error_pct:9.3f} {p.nrmse_pct:8.2f} {p.r2:7.4f} {p.max_abs_error_N:9.4g} | "
                  f"{t[0]:12.4g} {t[1]:9.4g} {t[2]:9.4g}")
    laden = [p.rms_error_pct for lc in rep.load_cases if lc.payload_kg > 10000 for p in lc.per_run]
    print(f"mean thesis metric over the laden cases: {np.mean(laden):.3f} % (thesis: 5.42 %)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
