"""Swarm evaluation: the vectorised LoadCaseSimulator against the plain per-particle reference.

Nine 12 s braking-like runs (10/20/30 t x 60/80/100 km/h, synthesised here in memory) at 40 Hz
and at 1 kHz; 100 particles; the ``velocity`` and ``lagged`` models with measured F_zh. One swarm
evaluation is the weighted RMS residual of every particle over all nine runs
(``LoadCaseSimulator.residual_rms`` against ``model.hitch_naive.naive_residual_rms``: a Python loop
over particles and, for ``lagged``, over samples).

The naive lagged case at 1 kHz is timed on a subset of the particles and scaled to the full swarm
(the table says so). Both results are checked to agree. Times are the best of ``--repeat`` runs of
each side, on one BLAS thread (the machine is shared; set ``--threads`` to change it).

Run: ``.venv/bin/python bench/bench_simulate.py [--particles 100] [--subset 5] [--repeat 3]``
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from _benchutil import best_time, limit_blas_threads

limit_blas_threads()  # before numpy is imported: BLAS reads its thread count then

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.hitch import get_model  # noqa: E402
from model.hitch_naive import naive_residual_rms, synthetic_braking_run  # noqa: E402
from model.simulate import LoadCaseSimulator  # noqa: E402

PAYLOADS_KG = (10_000, 20_000, 30_000)
SPEEDS_KMH = (60, 80, 100)


def nine_runs(rate_hz: float) -> list:
    return [
        synthetic_braking_run(f"BR{p // 1000:02d}{s:03d}", payload_kg=p, speed_kmh=s,
                              rate_hz=rate_hz, duration_s=12.0, seed=i)
        for i, (p, s) in enumerate((p, s) for p in PAYLOADS_KG for s in SPEEDS_KMH)
    ]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--particles", type=int, default=100)
    ap.add_argument("--subset", type=int, default=5,
                    help="particles timed for the naive lagged model at 1 kHz (then scaled)")
    ap.add_argument("--repeat", type=int, default=3, help="best of this many runs of each side")
    ap.add_argument("--threads", default="1", help="BLAS threads (read before numpy is imported)")
    args = ap.parse_args(argv)
    P = args.particles

    rows = []
    for rate in (40.0, 1000.0):
        runs = nine_runs(rate)
        n_samples = sum(r.n_samples for r in runs)
        for name in ("velocity", "lagged"):
            model = get_model(name)
            sim = LoadCaseSimulator(model, runs)
            lo, hi = model.default_bounds(runs)
            theta = lo + (hi - lo) * np.random.default_rng(0).random((P, model.n_params))
            sim.residual_rms(theta)  # warm-up: FFT plans, caches
            t_vec, fast = best_time(lambda sim=sim, theta=theta: sim.residual_rms(theta), args.repeat)

            subset = P
            if name == "lagged" and rate > 100:
                subset = min(P, args.subset)
            t_naive, slow = best_time(
                lambda model=model, theta=theta[:subset], runs=runs:
                naive_residual_rms(model, theta, runs), args.repeat)
            t_naive *= P / subset
            agree = float(np.max(np.abs(fast[:subset] / slow - 1.0)))
            note = "" if subset == P else f"naive timed on {subset} particles, x{P / subset:g}"
            rows.append((f"{rate:g} Hz", name, n_samples, t_vec, t_naive, t_naive / t_vec, agree, note))
            if model.is_linear:
                # What a linear model's fit can use instead: the cost from the weighted normal
                # equations, O(P k^2) per swarm once G = X^T W X is built.
                t_build, ne = best_time(sim.normal_equations, 1)
                lin = theta

                def cost(ne=ne, lin=lin):
                    quad = (np.einsum("pk,kl,pl->p", lin, ne.gram, lin) - 2.0 * lin @ ne.moment
                            + ne.yy)
                    return np.sqrt(np.maximum(quad, 0.0) / ne.weight_sum)

                t_ne, via_ne = best_time(cost, args.repeat)
                rows.append((f"{rate:g} Hz", name + "*", n_samples, t_ne, t_naive, t_naive / t_ne,
                             float(np.max(np.abs(via_ne / fast - 1.0))),
                             f"* normal equations (G built once in {t_build * 1e3:.3g} ms)"))

    print(f"swarm evaluation: {P} particles x 9 runs of 12 s (residual RMS per particle); "
          f"best of {args.repeat}, BLAS threads {os.environ['OPENBLAS_NUM_THREADS']}")
    head = (f"{'rate':>8}  {'model':<10} {'samples':>8}  {'vectorised ms':>13}  {'naive ms':>10}  "
            f"{'ratio':>8}  {'max rel diff':>12}  note")
    print(head)
    print("-" * len(head))
    for rate, name, n, tv, tn, ratio, agree, note in rows:
        print(f"{rate:>8}  {name:<10} {n:>8}  {tv * 1e3:>13.3g}  {tn * 1e3:>10.4g}  {ratio:>7.1f}x  "
              f"{agree:>12.1e}  {note}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
