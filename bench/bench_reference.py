"""Time the reference simulator: the nine thesis runs in one batch against nine single integrations.

The simulator's cost per step is numpy call overhead far more than arithmetic, so a batch of nine
costs little more than a batch of one; this prints by how much. Default settings (12 s runs,
0.025 s output, 2.5 ms step). Times are the best of ``--repeat`` rounds.

    .venv/bin/python bench/bench_reference.py [--repeat 3]
"""

from __future__ import annotations

import argparse

import numpy as np
from _benchutil import best_time

from model.reference import DEFAULT_PAYLOADS_KG, DEFAULT_SPEEDS_KMH, simulate_braking
from model.reference_params import DEFAULT_PARAMS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3, help="rounds per measurement (best is kept)")
    args = parser.parse_args(argv)
    cases = [(p, s) for p in DEFAULT_PAYLOADS_KG for s in DEFAULT_SPEEDS_KMH]
    steps = round(DEFAULT_PARAMS.duration_s / DEFAULT_PARAMS.max_step_s)

    simulate_braking(cases[:1], params=DEFAULT_PARAMS.replace(duration_s=1.5))  # warm-up
    t_batch, batch = best_time(lambda: simulate_braking(cases), args.repeat)
    t_one, _ = best_time(lambda: simulate_braking(cases[:1]), args.repeat)
    t_singles, singles = best_time(lambda: [simulate_braking([c])[0] for c in cases], args.repeat)
    same = all(np.array_equal(a.data, b.data) for a, b in zip(batch, singles, strict=True))

    n = len(cases)
    rows = [
        ("nine runs, one batch", t_batch, t_batch / n, t_batch / steps * 1e6, 1.0),
        ("one run, batch of one", t_one, t_one, t_one / steps * 1e6, t_one / t_batch),
        ("nine runs one by one", t_singles, t_singles / n, t_singles / steps * 1e6, t_singles / t_batch),
    ]
    print(f"reference simulator, {len(cases)} configurations x {DEFAULT_PARAMS.duration_s:g} s, "
          f"{steps} steps of {DEFAULT_PARAMS.max_step_s * 1e3:g} ms, best of {args.repeat}")
    print(f"{'case':<24} {'time (s)':>9} {'per run (s)':>12} {'us per step':>12} {'vs batch':>9}")
    for label, t, per_run, per_step, ratio in rows:
        print(f"{label:<24} {t:9.3f} {per_run:12.3f} {per_step:12.1f} {ratio:8.2f}x")
    print(f"batch speed-up over one by one: {t_singles / t_batch:.2f}x; "
          f"batch rows bit-identical to single runs: {same}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
