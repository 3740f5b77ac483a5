"""Equation-error against output-error coefficients in the closed loop, on the reference runs.

Simulates the nine reference runs (10, 20, 30 t at 60, 80, 100 km/h) in memory and fits the
velocity model to them with ``objective="equation-error"`` and ``objective="output-error"``
(default swarm, no compared model, no cross-validation), printing per load case the closed-loop
summary of the reported coefficients (mean and largest F_xh NRMSE, mean speed RMSE, largest
absolute stopping-distance error, stable runs), the open-loop cost and, for the output-error fit,
its closed-loop costs before and after, iterations, evaluations and rejected particles; and the
wall time of each fit with its ``closed_loop`` and ``output_error`` stages.

Run: ``.venv/bin/python bench/bench_output_error.py [--interval 0.025] [--speed-weight N_PER_MPS]``;
``--equation-error-only`` times the default fit (legacy compared, cross-validated) with the
closed loop off and on instead, e.g. at ``--interval 0.001``.
(``docs/closed-loop.md`` gives the figures measured with it).
"""

from __future__ import annotations

import argparse
import time

from model.reference import simulate_braking
from model.run import build_run
from optim.fit import FitOptions, fit_runs


def _num(x, spec: str) -> str:
    return "n/a" if x is None else format(x, spec)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--interval", type=float, default=0.025, help="sample interval (s)")
    ap.add_argument("--speed-weight", type=float, default=0.0,
                    help="output_error_speed_weight (N per m/s)")
    ap.add_argument("--equation-error-only", action="store_true",
                    help="only the equation-error fit, with the closed loop on and off (what "
                    "the closed-loop metrics cost, e.g. at --interval 0.001)")
    args = ap.parse_args()
    cases = [(p, v) for p in (10000.0, 20000.0, 30000.0) for v in (60.0, 80.0, 100.0)]
    runs = [build_run(r) for r in simulate_braking(cases, interval_s=args.interval)]
    if args.equation_error_only:
        for closed_loop in (False, True):
            t0 = time.perf_counter()
            rep = fit_runs(runs, FitOptions(closed_loop=closed_loop))
            print(f"equation-error (compared with legacy, cross-validated), closed_loop "
                  f"{closed_loop}: {time.perf_counter() - t0:.2f} s wall, of which closed_loop "
                  f"{rep.timings.get('closed_loop', 0):.2f} s")
        return
    for objective in ("equation-error", "output-error"):
        t0 = time.perf_counter()
        rep = fit_runs(runs, FitOptions(objective=objective, compare=(), cross_validate=False,
                                        output_error_speed_weight=args.speed_weight))
        wall = time.perf_counter() - t0
        print(f"{objective}: {wall:.1f} s wall (closed_loop {rep.timings.get('closed_loop', 0):.2f}"
              f" s, output_error {rep.timings.get('output_error', 0):.1f} s)")
        for lc in rep.load_cases:
            sm = lc.closed_loop["summary"]
            line = (f"  {lc.payload_kg:g} kg: loop F_xh NRMSE mean "
                    f"{_num(sm['fx_nrmse_pct_mean'], '.2f')} % max {_num(sm['fx_nrmse_pct_max'], '.2f')}"
                    f" %, speed RMSE mean {_num(sm['speed_rmse_mps_mean'], '.3f')} m/s, max |stop "
                    f"error| {_num(sm['stop_distance_error_m_max_abs'], '.2f')} m, stable "
                    f"{sm['stable']}/{sm['runs']}; open-loop cost {lc.cost_rms_N:.1f} N")
            oe = lc.output_error
            if oe:
                line += (f"; loop cost {_num(oe['cost_equation_error'], '.1f')} -> "
                         f"{_num(oe['cost_output_error'], '.1f')} N, {oe['iterations']} iterations,"
                         f" {oe['evaluations']} evaluations, rejected {oe['rejected']}")
            print(line)


if __name__ == "__main__":
    main()
