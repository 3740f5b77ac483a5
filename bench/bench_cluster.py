"""One process against a Dask cluster of two workers on this machine.

Generates its data with ``hitchfit generate`` (VS files), starts a ``dask scheduler`` and one
``hitchfit worker --nworkers 2`` on 127.0.0.1, then times, side by side in one run:

===========================================  =================================================
row                                          what runs
===========================================  =================================================
parameter study, one process (reference)     ``hitchfit fit STUDY --out OUT --no-plots``:
                                             6 payloads x 17 speeds at 1 kHz, velocity model
parameter study, cluster of 2 workers        the same with ``--dask-scheduler ADDRESS``: each
                                             payload (load case) a task
the same two rows with the lagged model      ``--model lagged --compare velocity``
twelve small fits, one process               twelve fits of nine 40 Hz runs (3 payloads),
                                             one after another in this process
twelve small fits, cluster of 2 workers      the same twelve submitted at once, one thread
                                             each (``fit_on_cluster``), 36 tasks
===========================================  =================================================

Each row prints its wall time and its ratio to the one-process row of its kind (a ratio below 1:
the cluster is faster). Two workers can at best halve a time; the cluster pays for reading the
runs in every task (each task reads all runs of its fit), for its scheduler and for the
processes' own start. The machine is shared (two cores), so expect noise of some percent. The
reports are compared too: parameters and costs must be equal bit for bit.

Run: ``.venv/bin/python bench/bench_cluster.py [--quick] [--keep DIR]``
(``--quick``: 3 payloads x 5 speeds instead of 6 x 17.)
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

EXE = str(Path(sys.executable).with_name("hitchfit"))
STUDY = {"payloads": ",".join(str(p) for p in range(5000, 30001, 5000)),
         "speeds": ",".join(str(s) for s in range(40, 121, 5))}
QUICK_STUDY = {"payloads": "10000,20000,30000", "speeds": "60,70,80,90,100"}
NINE = {"payloads": "10000,20000,30000", "speeds": "60,80,100"}
FIT = ["--model", "velocity", "--compare", "legacy", "--particles", "30", "--iterations", "60",
       "--restarts", "2", "--seed", "3"]
FIT_LAGGED = ["--model", "lagged", "--compare", "velocity", *FIT[4:]]
"""The same study with the slowest model of the catalogue: enough work per load case for two
workers to show (the velocity fit of 102 runs takes about 2 s, most of it fixed costs)."""
SMALL = {"model": "velocity", "compare": ("legacy",), "particles": 20, "iterations": 40,
         "restarts": 2}


def _generate(out: Path, interval_s: float, grid: dict[str, str]) -> Path:
    subprocess.run([EXE, "generate", str(out), "--format", "vs", "--interval", str(interval_s),
                    "--payloads", grid["payloads"], "--speeds", grid["speeds"]], check=True,
                   stdout=subprocess.DEVNULL)
    return out


def _timed(cmd: list[str]) -> float:
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


class Cluster:
    """A ``dask scheduler`` and ``hitchfit worker --nworkers 2`` on 127.0.0.1."""

    def __init__(self, work: Path):
        self.work = work
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> str:
        info = self.work / "scheduler.json"
        log = (self.work / "cluster.log").open("w")
        self.procs.append(subprocess.Popen(
            [sys.executable, "-m", "dask", "scheduler", "--host", "127.0.0.1", "--port", "0",
             "--no-dashboard", "--scheduler-file", str(info)],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        while not info.exists():
            time.sleep(0.1)
        self.address = json.loads(info.read_text())["address"]
        self.procs.append(subprocess.Popen(
            [EXE, "worker", self.address, "--nworkers", "2", "--memory-limit", "2GB"],
            stdout=log, stderr=subprocess.STDOUT, start_new_session=True))
        from distributed import Client

        with Client(self.address, timeout=30) as client:
            client.wait_for_workers(2, timeout=120)
        return self.address

    def __exit__(self, *exc: object) -> None:
        for proc in reversed(self.procs):
            try:
                os.killpg(proc.pid, signal.SIGTERM)
                proc.wait(timeout=30)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                os.killpg(proc.pid, signal.SIGKILL)


def _same(a: Path, b: Path) -> bool:
    ra, rb = (json.loads((p / "report.json").read_text()) for p in (a, b))
    return all(x["parameters"] == y["parameters"] and x["cost_rms_N"] == y["cost_rms_N"]
               for x, y in zip(ra["load_cases"], rb["load_cases"], strict=True))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="a smaller parameter study")
    parser.add_argument("--keep", type=Path, help="work in and keep this directory")
    args = parser.parse_args()
    work = args.keep or Path(tempfile.mkdtemp(prefix="hitchfit-bench-cluster-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        load0 = os.getloadavg()[0]
        grid = QUICK_STUDY if args.quick else STUDY
        n = len(grid["payloads"].split(",")) * len(grid["speeds"].split(","))
        study = _generate(work / "study", 0.001, grid)
        nine = _generate(work / "nine", 0.025, NINE)
        rows: list[tuple[str, float, float]] = []
        with Cluster(work) as address:
            local = _timed([EXE, "fit", str(study), "--out", str(work / "local"), "--no-plots",
                            "--quiet", *FIT])
            remote = _timed([EXE, "fit", str(study), "--out", str(work / "cluster"),
                             "--no-plots", "--quiet", *FIT, "--dask-scheduler", address])
            same = _same(work / "local", work / "cluster")
            rows.append((f"parameter study ({n} runs, 1 kHz), velocity fit", local, 1.0))
            rows.append(("  ... on a cluster of 2 workers", remote, remote / local))
            local = _timed([EXE, "fit", str(study), "--out", str(work / "local-lagged"),
                            "--no-plots", "--quiet", *FIT_LAGGED])
            remote = _timed([EXE, "fit", str(study), "--out", str(work / "cluster-lagged"),
                             "--no-plots", "--quiet", *FIT_LAGGED, "--dask-scheduler", address])
            same = same and _same(work / "local-lagged", work / "cluster-lagged")
            rows.append((f"parameter study ({n} runs, 1 kHz), lagged fit", local, 1.0))
            rows.append(("  ... on a cluster of 2 workers", remote, remote / local))

            from app.cli.fit import load_runs
            from app.executors.dask import fit_on_cluster
            from model.formats import expand_inputs
            from optim.fit import FitOptions, fit_runs

            runs = load_runs([nine])
            sources = [(str(p), kw) for p, kw in expand_inputs([nine])]
            options = [FitOptions(**SMALL, seed=i) for i in range(12)]
            t0 = time.perf_counter()
            for o in options:
                fit_runs(runs, o)
            seq = time.perf_counter() - t0
            t0 = time.perf_counter()
            with ThreadPoolExecutor(12) as pool:
                list(pool.map(lambda o: fit_on_cluster(runs, sources, o, address), options))
            par = time.perf_counter() - t0
            rows.append(("twelve small fits (9 runs, 40 Hz), one process", seq, 1.0))
            rows.append(("  ... submitted at once to 2 workers", par, par / seq))
        print(f"load average (1 min) before and after: {load0:.2f}, {os.getloadavg()[0]:.2f} "
              f"on {os.cpu_count()} cores (a cluster on a busy machine cannot be faster)\n")
        print(f"{'row':<52} {'time (s)':>9} {'ratio':>7}")
        for label, t, ratio in rows:
            print(f"{label:<52} {t:9.2f} {ratio:7.2f}")
        print(f"\nparameter study reports equal bit for bit: {same}")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
