"""Closed-loop swarm evaluation: all particles x runs in one integration against particle by particle.

The nine reference runs (10/20/30 t x 60/80/100 km/h, 12 s, from :mod:`model.reference`) at 40 Hz
and at 1 kHz; 40 particles scattered by 5 % about the equation-error optimum of each model (measured
F_zh). One swarm evaluation is :func:`model.closed_loop.simulate_loop` of the whole swarm over the
nine runs; "per particle" calls it once per particle (the same code with a swarm of one, so the ratio
is what the vectorisation over particles buys). At 1 kHz the per-particle side is timed on
``--subset`` particles and scaled to the swarm (the table says so). Both sides are checked to agree.
Times are the best of ``--repeat`` runs, on one BLAS thread (``--threads`` to change).

``--consistency`` prints instead the replay of the measured F_xh against the record (the figures
``tests/model/test_closed_loop.py`` states its tolerances from).

Run: ``.venv/bin/python bench/bench_loop.py [--particles 40] [--subset 5] [--repeat 2]``
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from _benchutil import best_time, limit_blas_threads

limit_blas_threads()  # before numpy is imported: BLAS reads its thread count then

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.closed_loop import prepare_loop, replay_measured, simulate_loop  # noqa: E402
from model.hitch import get_model  # noqa: E402
from model.reference import DEFAULT_PAYLOADS_KG, DEFAULT_SPEEDS_KMH, simulate_braking  # noqa: E402
from model.run import build_run  # noqa: E402

CASES = [(pl, sp) for pl in DEFAULT_PAYLOADS_KG for sp in DEFAULT_SPEEDS_KMH]


def _runs(interval_s: float, noise: float = 0.0):
    return [build_run(r) for r in simulate_braking(CASES, interval_s=interval_s, noise=noise, seed=3)]


def _swarm(model, runs, n: int) -> np.ndarray:
    X = np.concatenate([model.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    best = np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale
    rng = np.random.default_rng(0)
    return best * (1.0 + 0.05 * rng.standard_normal((n, best.size)))


def _stop_index(run) -> int:
    done = (run.time_s > run.brake_onset_s) & (run.speed_mps <= 0)
    return int(np.argmax(done)) if done.any() else run.n_samples


def consistency() -> None:
    print("| runs | speed until stop (m/s) | speed, whole run (m/s) | displacement (m) |")
    print("|---|---|---|---|")
    clean = _runs(0.025)
    for label, interval, noise in (("40 Hz", 0.025, 0.0), ("1 kHz", 0.001, 0.0),
                                   ("40 Hz, noise 0.01", 0.025, 0.01)):
        runs = _runs(interval, noise)
        truth = clean if noise else runs
        res = replay_measured(runs)
        dv_stop = max(float(np.abs(res.speed_mps[0, i] - r.speed_mps)[: _stop_index(r)].max())
                      for i, r in enumerate(truth))
        dv = max(float(np.abs(res.speed_mps[0, i] - r.speed_mps).max()) for i, r in enumerate(truth))
        dx = max(float(np.abs(res.displacement_m[0, i] - r.displacement_m).max())
                 for i, r in enumerate(truth))
        against = " (against the noise-free runs)" if noise else ""
        print(f"| {label}{against} | {dv_stop:.4f} | {dv:.4f} | {dx:.4f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--particles", type=int, default=40)
    parser.add_argument("--subset", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--threads", default="1")
    parser.add_argument("--models", default="velocity,two-mode")
    parser.add_argument("--rates", default="40,1000", help="sample rates (Hz), comma-separated")
    parser.add_argument("--subset-all", action="store_true",
                        help="time the per-particle side on --subset particles at every rate")
    parser.add_argument("--consistency", action="store_true")
    args = parser.parse_args()
    if args.consistency:
        consistency()
        return
    print(f"closed-loop swarm evaluation: {args.particles} particles x 9 runs of 12 s, "
          "measured F_zh, one BLAS thread\n")
    print("| model | rate | samples/run | swarm (s) | per particle (s) | ratio | note |")
    print("|---|---|---|---|---|---|---|")
    rates = {"40": ("40 Hz", 0.025), "1000": ("1 kHz", 0.001)}
    for label, interval in (rates[r] for r in args.rates.split(",")):
        runs = _runs(interval)
        for name in args.models.split(","):
            model = get_model(name)
            theta = _swarm(model, runs, args.particles)
            inp = prepare_loop(runs, model)
            t_swarm, res = best_time(lambda i=inp, m=model, t=theta: simulate_loop(i, m, t), args.repeat)
            subset = args.subset_all or interval < 0.025
            count = min(args.subset, args.particles) if subset else args.particles

            def one_by_one(count=count, theta=theta, model=model, inp=inp):
                return [simulate_loop(inp, model, theta[p:p + 1]) for p in range(count)]

            t_one, singles = best_time(one_by_one, 1 if count < args.particles else args.repeat)
            for p, single in enumerate(singles):
                if not np.allclose(single.speed_mps[0], res.speed_mps[p], rtol=1e-9, atol=1e-9):
                    raise SystemExit(f"{name} {label}: particle {p} differs from the swarm")
            t_one *= args.particles / count
            note = "" if count == args.particles else f"per particle timed on {count}, scaled"
            print(f"| {name} | {label} | {runs[0].n_samples} | {t_swarm:.3f} | {t_one:.3f} | "
                  f"{t_one / t_swarm:.1f} | {note} |")


if __name__ == "__main__":
    main()
