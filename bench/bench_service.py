"""Service benchmark: the nine reference runs over HTTP, and fits run four at once vs one at a time.

Starts a real ``hitchfit serve`` (uvicorn, SQLite, worker processes) on a free loopback port with
its own data directory, then measures

1. the wall time from the first upload to the finished report for the nine reference runs
   (upload, ``POST /fits`` with the engine's defaults, poll, fetch the Markdown report);
2. the time per fit when ``--fits`` fits (default 4) of the same nine runs are submitted one at
   a time (each waits for the previous) against all at once (the pool runs them in parallel).

Prints a table of times and ratios. Run: ``.venv/bin/python bench/bench_service.py``.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_server(data_dir: Path, workers: int) -> tuple[subprocess.Popen, str]:
    port = _free_port()
    exe = Path(sys.executable).with_name("hitchfit")
    env = {k: v for k, v in os.environ.items() if not k.startswith("HITCHFIT_")}
    env.update(HITCHFIT_DATA_DIR=str(data_dir), HITCHFIT_WORKERS=str(workers),
               HITCHFIT_LOG_LEVEL="warning", MPLBACKEND="Agg")
    proc = subprocess.Popen([str(exe), "serve", "--port", str(port)], cwd=data_dir.parent, env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            health = httpx.get(f"{url}/health", timeout=2)
            if health.status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("hitchfit serve did not start")


def _wait(api: httpx.Client, fit_id: str) -> dict:
    while True:
        fit = api.get(f"/fits/{fit_id}").json()
        if fit["status"] not in ("queued", "running"):
            if fit["status"] != "succeeded":
                raise SystemExit(f"fit {fit_id} {fit['status']}: {fit['error']}")
            return fit
        time.sleep(0.05)


def _fit(api: httpx.Client, run_ids: list[str], seed: int, pso: dict) -> tuple[float, dict]:
    t0 = time.perf_counter()
    r = api.post("/fits", json={"run_ids": run_ids, "pso": {**pso, "seed": seed}})
    r.raise_for_status()
    fit = _wait(api, r.json()["id"])
    return time.perf_counter() - t0, fit


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=4, help="server worker processes")
    parser.add_argument("--fits", type=int, default=4, help="fits run at once")
    parser.add_argument("--particles", type=int, default=None)
    parser.add_argument("--iterations", type=int, default=None)
    parser.add_argument("--restarts", type=int, default=None)
    args = parser.parse_args()
    pso = {k: v for k, v in (("particles", args.particles), ("iterations", args.iterations),
                             ("restarts", args.restarts)) if v is not None}

    from model.reference import generate_dataset

    with tempfile.TemporaryDirectory(prefix="hitchfit-bench-") as tmp:
        root = Path(tmp)
        generate_dataset(root / "runs", fmt="csv-native", interval_s=0.025)
        files = sorted((root / "runs").glob("BR*.csv"))
        proc, url = _start_server(root / "data", args.workers)
        try:
            api = httpx.Client(base_url=url, timeout=120)
            # 1. upload -> finished report, the nine runs
            t0 = time.perf_counter()
            run_ids = []
            for path in files:
                r = api.post("/runs", files={"files": (path.name, path.read_bytes())})
                r.raise_for_status()
                run_ids.append(r.json()["id"])
            t_upload = time.perf_counter() - t0
            _, fit = _fit(api, run_ids, 0, pso)
            report_md = api.get(f"/fits/{fit['id']}/report", params={"format": "md"})
            report_md.raise_for_status()
            t_total = time.perf_counter() - t0
            engine_s = fit["report"].get("elapsed_s", float("nan"))

            # 2. one at a time, then all at once
            sequential = [_fit(api, run_ids, 100 + i, pso)[0] for i in range(args.fits)]
            t1 = time.perf_counter()
            with ThreadPoolExecutor(args.fits) as pool:
                concurrent = list(pool.map(lambda i: _fit(api, run_ids, 200 + i, pso)[0],
                                           range(args.fits)))
            makespan = time.perf_counter() - t1
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()

    n = args.fits
    seq_mean = sum(sequential) / n
    conc_mean = sum(concurrent) / n
    cores = os.cpu_count()
    print(f"hitchfit service benchmark: nine reference runs (0.025 s), SQLite, {args.workers} "
          f"workers, {cores} cores; PSO {pso or 'engine defaults'}")
    print()
    print(f"{'nine runs over HTTP':<44}{'seconds':>10}")
    print(f"{'  upload (9 POST /runs)':<44}{t_upload:>10.2f}")
    print(f"{'  fit engine time (report elapsed_s)':<44}{engine_s:>10.2f}")
    print(f"{'  upload -> finished report (total)':<44}{t_total:>10.2f}")
    print()
    print(f"{'fits of the nine runs':<30}{'makespan s':>12}{'per fit s':>12}{'fit latency s':>15}"
          f"{'ratio':>8}")
    print(f"{f'{n} one at a time':<30}{sum(sequential):>12.2f}{sum(sequential) / n:>12.2f}"
          f"{seq_mean:>15.2f}{1.0:>8.2f}")
    print(f"{f'{n} at once':<30}{makespan:>12.2f}{makespan / n:>12.2f}{conc_mean:>15.2f}"
          f"{(makespan / n) / (sum(sequential) / n):>8.2f}")
    print()
    print("per fit = makespan / fits (throughput); fit latency = mean time from POST /fits to "
          "succeeded; ratio = per-fit time against one at a time (< 1: running at once pays)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
