"""How a fit's time grows with the work, measured as a user meets it: the command line and HTTP.

Generates its data with ``hitchfit generate`` (VS files), then times, side by side in one run:

=====================================================  ============================================
row                                                    what runs
=====================================================  ============================================
nine runs, 40 Hz, velocity (the reference row)         ``hitchfit fit DIR --out OUT --no-plots``
nine runs, 1 kHz, velocity                             the same at a 1 ms output interval
102 runs, 1 kHz, velocity                              6 payloads x 17 speeds, default CV/comparison
nine runs, 40 Hz, lagged                               ``--model lagged``
nine runs, 1 kHz, lagged                               (minutes today: ``--quick`` leaves it out)
nine runs, 40 Hz, velocity, over HTTP                  upload nine runs, ``POST /fits``, poll until
                                                       ``succeeded`` (a ``hitchfit serve`` on
                                                       loopback, SQLite, one worker)
first PNG of that fit over HTTP                        ``GET`` of its first plot link
=====================================================  ============================================

Each row prints its wall time and its ratio to the reference row. Every number is one run of a
fresh process (a user's fit starts one), on one BLAS thread; the machine is shared, so expect
noise of some percent. The fit's own report says where its time went: the second table gives
its stages (``timings`` in report.json); the rest of a row's wall time is the process's start-up
and imports.

Run: ``.venv/bin/python bench/bench_scaling.py [--quick] [--keep DIR]``
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

HITCHFIT = [str(Path(sys.executable).with_name("hitchfit"))]
NINE = {"payloads": "10000,20000,30000", "speeds": "60,80,100"}
STUDY = {"payloads": ",".join(str(p) for p in range(5000, 30001, 5000)),
         "speeds": ",".join(str(s) for s in range(40, 121, 5))}


def _run(args: list[str]) -> float:
    t0 = time.perf_counter()
    proc = subprocess.run(HITCHFIT + args, capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"hitchfit {' '.join(args)} failed ({proc.returncode}):\n{proc.stderr}")
    return elapsed


def _generate(out: Path, interval_s: float, grid: dict[str, str]) -> Path:
    _run(["generate", str(out), "--format", "vs", "--interval", str(interval_s),
          "--payloads", grid["payloads"], "--speeds", grid["speeds"]])
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _http_rows(runs_dir: Path, work: Path) -> tuple[float, float]:
    """(upload -> succeeded, first PNG) in seconds, against a fresh ``hitchfit serve``."""
    import httpx

    port = _free_port()
    env = dict(os.environ, HITCHFIT_DATA_DIR=str(work / "data"), HITCHFIT_WORKERS="1")
    server = subprocess.Popen(HITCHFIT + ["serve", "--host", "127.0.0.1", "--port", str(port)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        with httpx.Client(base_url=base, timeout=60) as api:
            for _ in range(600):
                try:
                    if api.get("/health").status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.1)
            else:
                raise SystemExit("hitchfit serve did not answer /health within a minute")
            t0 = time.perf_counter()
            ids = []
            for vs in sorted(runs_dir.glob("BR*.vs")):
                files = [("files", (vs.name, vs.read_bytes())),
                         ("files", (vs.with_suffix(".vsb").name, vs.with_suffix(".vsb").read_bytes()))]
                r = api.post("/runs", files=files)
                r.raise_for_status()
                ids.append(r.json()["id"])
            r = api.post("/fits", json={"run_ids": ids})
            r.raise_for_status()
            fit_id = r.json()["id"]
            while True:
                fit = api.get(f"/fits/{fit_id}").json()
                if fit["status"] in ("succeeded", "failed", "cancelled"):
                    break
                time.sleep(0.05)
            fitted = time.perf_counter() - t0
            if fit["status"] != "succeeded":
                raise SystemExit(f"the HTTP fit ended {fit['status']}: {fit.get('error')}")
            png = next(u for u in fit["links"]["plots"] if u.endswith(".png"))
            t1 = time.perf_counter()
            api.get(png).raise_for_status()
            return fitted, time.perf_counter() - t1
    finally:
        server.terminate()
        server.wait(timeout=30)


def _lean_pso(objective, lo: np.ndarray, hi: np.ndarray, particles: int, iterations: int,
              seed: int) -> float:
    """The standard inertia-weight global-best update in plain numpy (the same constants,
    clipped to the box as pyswarms' ``intermediate`` handling does not: this is the floor of
    the bookkeeping, not a replacement). Returns the best cost."""
    from optim.pso import CLERC

    rng = np.random.default_rng(seed)
    x = rng.uniform(lo, hi, (particles, lo.size))
    v = np.zeros_like(x)
    f = objective(x)
    pbest, pcost = x.copy(), f.copy()
    g = int(np.argmin(pcost))
    w, c1, c2 = CLERC["w"], CLERC["c1"], CLERC["c2"]
    for _ in range(iterations):
        r1, r2 = rng.random(x.shape), rng.random(x.shape)
        v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (pbest[g] - x)
        x = np.clip(x + v, lo, hi)
        f = objective(x)
        better = f < pcost
        pbest[better], pcost[better] = x[better], f[better]
        g = int(np.argmin(pcost))
    return float(pcost[g])


def _pso_overhead(runs_dir: Path, particles: int = 40, iterations: int = 200) -> None:
    """pyswarms (through optim.pso.minimize) against a lean numpy loop: the same particles,
    iterations and cost function (the nine 40 Hz runs' velocity objective from sufficient
    statistics), per iteration, and the cost function alone."""
    from app.cli.fit import load_runs
    from model.hitch import get_model
    from optim import pso
    from optim.objective import LinearObjective, ParameterLayout, build_simulator

    model = get_model("velocity")
    runs = load_runs([runs_dir])
    objective = LinearObjective(model, build_simulator(model, runs),
                                ParameterLayout.build(model))
    lo, hi = model.default_bounds(runs)
    x = np.random.default_rng(1).uniform(lo, hi, (particles, lo.size))
    reps = 2000
    t = time.perf_counter()
    for _ in range(reps):
        objective(x)
    cost_s = (time.perf_counter() - t) / reps
    t = time.perf_counter()
    pso.minimize(objective, lo, hi, particles=particles, iterations=iterations, restarts=1,
                 seed=0, ftol=0.0, stall_iterations=iterations + 1)
    pyswarms_s = (time.perf_counter() - t) / iterations
    t = time.perf_counter()
    _lean_pso(objective, lo, hi, particles, iterations, seed=0)
    lean_s = (time.perf_counter() - t) / iterations
    print(f"\nPSO per iteration ({particles} particles, {iterations} iterations, one restart, "
          "the velocity objective of the nine 40 Hz runs):")
    print(f"  cost function alone       {cost_s * 1e6:9.1f} us")
    print(f"  lean numpy loop           {lean_s * 1e6:9.1f} us  (1.00)")
    print(f"  optim.pso.minimize        {pyswarms_s * 1e6:9.1f} us  ({pyswarms_s / lean_s:.2f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="leave out the 1 kHz lagged row")
    parser.add_argument("--keep", type=Path, help="generate into and keep this directory")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="hitchfit-bench-scaling-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        t0 = time.perf_counter()
        nine40 = _generate(work / "nine-40hz", 0.025, NINE)
        nine1k = _generate(work / "nine-1khz", 0.001, NINE)
        study = _generate(work / "study-1khz", 0.001, STUDY)
        print(f"generated the runs in {time.perf_counter() - t0:.1f} s under {work}\n")

        rows: list[tuple[str, float]] = []
        stages: dict[str, dict[str, float]] = {}
        # Wall-time ratios to the reference row that the targets ask for.
        targets: dict[str, float] = {}

        def fit(label: str, runs: Path, *extra: str, target: float | None = None) -> None:
            out = work / f"out-{len(rows)}"
            if target is not None:
                targets[label] = target
            rows.append((label, _run(["fit", str(runs), "--out", str(out), "--no-plots", *extra])))
            stages[label] = json.loads((out / "report.json").read_text())["timings"]
            print(f"  {label}: {rows[-1][1]:.2f} s", flush=True)

        fit("nine runs, 40 Hz, velocity, no plots", nine40)
        fit("nine runs, 1 kHz, velocity", nine1k, target=1.3)
        fit(f"{len(list(study.glob('BR*.vs')))} runs, 1 kHz, velocity", study, target=3.0)
        fit("nine runs, 40 Hz, lagged", nine40, "--model", "lagged", target=3.0)
        if not args.quick:
            fit("nine runs, 1 kHz, lagged", nine1k, "--model", "lagged", target=5.0)
        fitted, png = _http_rows(nine40, work / "http")
        rows.append(("nine runs, 40 Hz, velocity, upload -> succeeded over HTTP", fitted))
        targets[rows[-1][0]] = 1.5
        rows.append(("first PNG of that fit over HTTP", png))
        targets[rows[-1][0]] = 0.5

        ref = rows[0][1]
        width = max(len(label) for label, _ in rows)
        print(f"\n{'work':<{width}}  {'wall s':>8}  {'ratio':>6}  {'target':>6}")
        for label, seconds in rows:
            target = targets.get(label)
            print(f"{label:<{width}}  {seconds:8.2f}  {seconds / ref:6.2f}  "
                  f"{'' if target is None else f'<= {target:g}':>6}")
        # Where each fit's time went, from its own report (seconds; the process's start-up and
        # imports are the rest of its wall time).
        names = ["reading", "statistics", "swarms", "polish", "metrics", "cross_validation",
                 "comparison", "closed_loop", "writing", "other", "total"]
        short = ["read", "stats", "swarms", "polish", "metrics", "cv", "compare", "loop",
                 "write", "other", "total"]
        print(f"\n{'where the time went (s)':<{width}}  " + "  ".join(f"{n:>7}" for n in short))
        for label, t in stages.items():
            print(f"{label:<{width}}  " + "  ".join(f"{t.get(n, 0.0):7.3f}" for n in names))
        _pso_overhead(nine40)
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
