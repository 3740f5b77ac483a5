"""Equation-error against output-error coefficients in the closed loop, on clean and noisy runs.

Simulates the nine reference runs (10, 20, 30 t at 60, 80, 100 km/h) in memory, clean and with
sensor noise (``--noise``, times each channel's standard deviation, as ``hitchfit generate
--noise``), and fits the velocity model to each set three ways with the default fit options
(legacy compared, cross-validated, default swarm): ``objective="equation-error"``, and
``objective="output-error"`` with the speed weights of ``--speed-weights`` (N per m/s). It prints:

- per set and fit, its wall time and its ratio to the equation-error fit of the same set, with
  the ``closed_loop`` and ``output_error`` stages;
- per load case, the closed-loop summary of the reported coefficients (mean and largest F_xh
  NRMSE, mean speed RMSE, largest absolute stopping-distance error, stable runs), and for an
  output-error fit its closed-loop cost before and after, iterations, evaluations and rejected
  particles by reason.

Run: ``.venv/bin/python bench/bench_output_error.py [--interval 0.025] [--noise 0.02]
[--speed-weights 0,20000]``; ``--equation-error-only`` times the default fit with the closed loop
off and on instead (what the closed-loop metrics cost, e.g. at ``--interval 0.001``).
(``docs/closed-loop.md`` gives the figures measured with it.)
"""

from __future__ import annotations

import argparse
import time

from model.reference import simulate_braking
from model.run import build_run
from optim.fit import FitOptions, fit_runs

CASES = [(p, v) for p in (10000.0, 20000.0, 30000.0) for v in (60.0, 80.0, 100.0)]


def _num(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def _runs(interval_s: float, noise: float):
    return [build_run(r) for r in simulate_braking(CASES, interval_s=interval_s, noise=noise)]


def _fit(runs, **options):
    t0 = time.perf_counter()
    rep = fit_runs(runs, FitOptions(**options))
    return rep, time.perf_counter() - t0


def _load_case_line(lc) -> str:
    sm = lc.closed_loop["summary"]
    line = (f"  {lc.payload_kg:g} kg: loop F_xh NRMSE mean {_num(sm['fx_nrmse_pct_mean'], '.2f')} "
            f"% max {_num(sm['fx_nrmse_pct_max'], '.2f')} %, speed RMSE mean "
            f"{_num(sm['speed_rmse_mps_mean'], '.3f')} m/s, max |stop error| "
            f"{_num(sm['stop_distance_error_m_max_abs'], '.2f')} m, stable "
            f"{sm['stable']}/{sm['runs']}; open-loop cost {lc.cost_rms_N:.1f} N")
    oe = lc.output_error
    if oe:
        line += (f"; loop cost {_num(oe['cost_equation_error'], '.1f')} -> "
                 f"{_num(oe['cost_output_error'], '.1f')} N, {oe['iterations']} iterations, "
                 f"{oe['evaluations']} evaluations, rejected {oe['rejected']}")
    return line


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interval", type=float, default=0.025, help="sample interval (s)")
    ap.add_argument("--noise", type=float, default=0.02,
                    help="sensor noise of the noisy set, times each channel's std (0: clean only)")
    ap.add_argument("--speed-weights", default="0,20000",
                    help="output_error_speed_weight values to fit with (N per m/s), comma-separated")
    ap.add_argument("--equation-error-only", action="store_true",
                    help="only the equation-error fit, with the closed loop on and off")
    args = ap.parse_args()
    if args.equation_error_only:
        runs = _runs(args.interval, 0.0)
        for closed_loop in (False, True):
            rep, wall = _fit(runs, closed_loop=closed_loop)
            print(f"equation-error (compared with legacy, cross-validated), closed_loop "
                  f"{closed_loop}: {wall:.2f} s wall, of which closed_loop "
                  f"{rep.timings.get('closed_loop', 0):.2f} s")
        return
    weights = [float(w) for w in args.speed_weights.split(",") if w.strip()]
    sets = [("clean", 0.0)] + ([(f"noise {args.noise:g}", args.noise)] if args.noise > 0 else [])
    for label, noise in sets:
        runs = _runs(args.interval, noise)
        ee, ee_wall = _fit(runs)
        print(f"{label}, equation-error: {ee_wall:.2f} s wall (ratio 1.00; closed_loop "
              f"{ee.timings.get('closed_loop', 0):.2f} s)")
        for lc in ee.load_cases:
            print(_load_case_line(lc))
        for w in weights:
            oe, oe_wall = _fit(runs, objective="output-error", output_error_speed_weight=w)
            print(f"{label}, output-error, speed weight {w:g} N per m/s: {oe_wall:.2f} s wall "
                  f"(ratio {oe_wall / ee_wall:.2f}; closed_loop "
                  f"{oe.timings.get('closed_loop', 0):.2f} s, output_error "
                  f"{oe.timings.get('output_error', 0):.2f} s)")
            for lc in oe.load_cases:
                print(_load_case_line(lc))


if __name__ == "__main__":
    main()
