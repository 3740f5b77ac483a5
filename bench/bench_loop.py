"""Closed-loop swarm evaluation: the fast path over particles x runs against particle by particle
and against the generic per-step path; the compiled kernel's first call in a fresh process.

The nine reference runs (10/20/30 t x 60/80/100 km/h, 12 s, from :mod:`model.reference`) at 40 Hz
and at 1 kHz; 40 particles scattered by 5 % about the equation-error optimum of each model (measured
F_zh; ``lagged`` at tau 0.1 s, zeta 0.7). One swarm evaluation is
:func:`model.closed_loop.simulate_loop` of the whole swarm over the nine runs (mode ``tyre-forces``,
the fast path: the model's loop form, its time loop compiled by numba in
:mod:`model.loop_kernel`). "per particle" calls it once per particle (the same code with a swarm
of one: a report's closed loop is one such call per model and load case); "generic" is the
swarm on the generic per-step path (``method="generic"``: the design columns evaluated at every
step, the code before the loop form; static models only). At 1 kHz the per-particle side is
timed on ``--subset`` particles and scaled to the swarm (the table says so); the generic side is
timed once. All sides are checked to agree. ``--brake-pressure`` adds the same evaluation in mode
``brake-pressure`` (the reference tractor driven by the brake signal) at 40 Hz. Times are the
best of ``--repeat`` runs, on one BLAS thread (``--threads`` to change).

``--fits`` adds, in the same run, the fits of ``bench/bench_output_error.py``: equation-error
against output-error coefficients in the loop per load case, on clean and noisy runs, with each
fit's time as a ratio to the equation-error fit.

``--first-call`` prints instead what a fresh process pays before its first loop: importing the
kernel (numba with it), and the first call's extra time over the second, with an empty numba cache
(compilation) and with the cache that run left (loading), each in a new interpreter.

``--consistency`` prints instead the replay of the measured F_xh against the record, in both modes
(the figures ``tests/model/test_closed_loop.py`` and ``test_closed_loop_brake.py`` state their
tolerances from).

Run: ``.venv/bin/python bench/bench_loop.py [--particles 40] [--subset 5] [--repeat 3]``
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
    static = model.base if model.n_dynamic else model
    X = np.concatenate([static.design(r) for r in runs])
    y = np.concatenate([r.hitch_fx_N for r in runs])
    scale = np.sqrt(np.mean(X**2, axis=0))
    best = np.linalg.lstsq(X / scale, y, rcond=None)[0] / scale
    rng = np.random.default_rng(0)
    theta = np.zeros((n, model.n_params))
    theta[:, model.linear_index] = best * (1.0 + 0.05 * rng.standard_normal((n, best.size)))
    if model.n_dynamic:
        theta[:, model.nonlinear_index[:2]] = [0.1, 0.7]
    return theta


def _stop_index(run) -> int:
    done = (run.time_s > run.brake_onset_s) & (run.speed_mps <= 0)
    return int(np.argmax(done)) if done.any() else run.n_samples


def consistency() -> None:
    from optim.closed_loop_metrics import stop_distance_m

    print("| mode | runs | speed until stop (m/s) | speed, whole run (m/s) | displacement (m) "
          "| stopping distance (m) |")
    print("|---|---|---|---|---|---|")
    clean = _runs(0.025)
    for mode in ("tyre-forces", "brake-pressure"):
        for label, interval, noise in (("40 Hz", 0.025, 0.0), ("1 kHz", 0.001, 0.0),
                                       ("40 Hz, noise 0.01", 0.025, 0.01)):
            runs = _runs(interval, noise)
            truth = clean if noise else runs
            res = replay_measured(runs, mode=mode)
            dv_stop = max(float(np.abs(res.speed_mps[0, i] - r.speed_mps)[: _stop_index(r)].max())
                          for i, r in enumerate(truth))
            dv = max(float(np.abs(res.speed_mps[0, i] - r.speed_mps).max())
                     for i, r in enumerate(truth))
            dx = max(float(np.abs(res.displacement_m[0, i] - r.displacement_m).max())
                     for i, r in enumerate(truth))
            ds = max(abs(stop_distance_m(r.time_s, res.speed_mps[0, i], res.displacement_m[0, i],
                                         r.brake_onset_s)
                         - stop_distance_m(r.time_s, r.speed_mps, r.displacement_m,
                                           r.brake_onset_s))
                     for i, r in enumerate(truth))
            against = " (against the noise-free runs)" if noise else ""
            print(f"| {mode} | {label}{against} | {dv_stop:.4f} | {dv:.4f} | {dx:.4f} | "
                  f"{ds:.4f} |")


_FIRST_CALL = r"""
import json, time
t0 = time.perf_counter()
import numpy as np
from model.closed_loop import prepare_loop, simulate_loop
from model.hitch import get_model
from model.reference import simulate_braking
from model.run import build_run
t1 = time.perf_counter()
import model.loop_kernel
t2 = time.perf_counter()
runs = [build_run(r) for r in simulate_braking([(10000.0, 60.0)], interval_s=0.025)]
model = get_model("two-mode")
inp = prepare_loop(runs, model)
theta = np.zeros((1, model.n_params))
times = []
for _ in range(2):
    t = time.perf_counter()
    simulate_loop(inp, model, theta)
    times.append(time.perf_counter() - t)
print(json.dumps({"import_model_s": t1 - t0, "import_kernel_s": t2 - t1,
                  "first_s": times[0], "second_s": times[1]}))
"""


def first_call() -> None:
    import json
    import os
    import subprocess
    import tempfile

    root = Path(__file__).resolve().parents[1]
    print("| process | import model.closed_loop (s) | then import model.loop_kernel (s) | "
          "first loop less second (s) | second loop (s) |")
    print("|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, NUMBA_CACHE_DIR=cache, PYTHONPATH=str(root))
        for label in ("empty cache (compiles)", "cache from the run above (loads)"):
            out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, cwd=root,
                                 check=True, capture_output=True, text=True).stdout
            t = json.loads(out.strip().splitlines()[-1])
            print(f"| {label} | {t['import_model_s']:.3f} | {t['import_kernel_s']:.3f} | "
                  f"{t['first_s'] - t['second_s']:.3f} | {t['second_s']:.4f} |", flush=True)


def _agree(name, label, res, other, what, tol_v):
    if not np.allclose(other.speed_mps, res.speed_mps, rtol=0, atol=tol_v):
        raise SystemExit(f"{name} {label}: the {what} differs from the swarm "
                         f"({np.max(np.abs(other.speed_mps - res.speed_mps)):.3g} m/s)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--particles", type=int, default=40)
    parser.add_argument("--subset", type=int, default=5)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--threads", default="1")
    parser.add_argument("--models", default="velocity,two-mode,lagged")
    parser.add_argument("--rates", default="40,1000", help="sample rates (Hz), comma-separated")
    parser.add_argument("--no-generic", action="store_true", help="skip the generic path")
    parser.add_argument("--brake-pressure", action="store_true",
                        help="also time mode brake-pressure at 40 Hz")
    parser.add_argument("--consistency", action="store_true")
    parser.add_argument("--first-call", action="store_true",
                        help="time the kernel's compilation and cache load in fresh processes")
    parser.add_argument("--fits", action="store_true",
                        help="then the output-error against equation-error fits "
                        "(bench/bench_output_error.py with its defaults)")
    args = parser.parse_args()
    if args.consistency:
        consistency()
        return
    if args.first_call:
        first_call()
        return
    P = args.particles
    print(f"closed-loop swarm evaluation: {P} particles x 9 runs of 12 s, measured F_zh, "
          "one BLAS thread\n")
    print("| mode | model | rate | samples/run | swarm (s) | per particle (s) | per particle / "
          "swarm | generic swarm (s) | generic / fast | note |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rates = {"40": ("40 Hz", 0.025), "1000": ("1 kHz", 0.001)}
    rows = [("tyre-forces", r) for r in args.rates.split(",")]
    if args.brake_pressure:
        rows.append(("brake-pressure", "40"))
    for mode, rate in rows:
        label, interval = rates[rate]
        runs = _runs(interval)
        for name in args.models.split(","):
            model = get_model(name)
            theta = _swarm(model, runs, P)
            inp = prepare_loop(runs, model, mode=mode)
            simulate_loop(inp, model, theta[:1])   # set-up (columns at unit states) cached
            t_swarm, res = best_time(lambda i=inp, m=model, t=theta: simulate_loop(i, m, t),
                                     args.repeat)
            count = min(args.subset, P) if (interval < 0.025 or mode != "tyre-forces") else P

            def one_by_one(count=count, theta=theta, model=model, inp=inp):
                return [simulate_loop(inp, model, theta[p:p + 1]) for p in range(count)]

            t_one, singles = best_time(one_by_one, 1 if count < P else args.repeat)
            for p, single in enumerate(singles):
                if not np.allclose(single.speed_mps[0], res.speed_mps[p], rtol=1e-9, atol=1e-9):
                    raise SystemExit(f"{name} {label}: particle {p} differs from the swarm")
            t_one *= P / count
            notes = [] if count == P else [f"per particle timed on {count}, scaled"]
            gen = gen_ratio = "-"
            if not args.no_generic and not model.n_dynamic and mode == "tyre-forces":
                t_gen, generic = best_time(
                    lambda i=inp, m=model, t=theta: simulate_loop(i, m, t, method="generic"),
                    1 if interval < 0.025 else min(args.repeat, 2))
                if model.loop_form().weight is None:
                    _agree(name, label, res, generic, "generic path", 1e-9)
                else:
                    # A blend: the generic path stops at a residual of 1e-6 m1 (the fast at 1e-8
                    # m1), and where the blend folds the balance (several accelerations balance
                    # it) the two may take different roots: count the loops that agree.
                    same = np.max(np.abs(generic.speed_mps - res.speed_mps), axis=2) < 1e-4
                    notes.append(f"{int(same.sum())}/{same.size} loops agree within 1e-4 m/s "
                                 "(the rest: another root of a folded blend)")
                gen, gen_ratio = f"{t_gen:.3f}", f"{t_gen / t_swarm:.1f}"
                if interval < 0.025:
                    notes.append("generic timed once")
            print(f"| {mode} | {name} | {label} | {runs[0].n_samples} | {t_swarm:.3f} | "
                  f"{t_one:.3f} | {t_one / t_swarm:.1f} | {gen} | {gen_ratio} | "
                  f"{'; '.join(notes)} |", flush=True)
    if args.fits:
        import bench_output_error

        print()
        sys.argv = sys.argv[:1]
        bench_output_error.main()


if __name__ == "__main__":
    main()
