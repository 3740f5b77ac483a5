"""Plots on demand: a fit over HTTP without drawing, its first plot drawn when asked, and the CLI.

Nine reference runs at 40 Hz (``model.reference.generate_dataset``, TruckSim's 0.025 s) are
fitted with the engine's defaults (seed 0)

1. by the CLI, ``hitchfit fit DIR --out OUT`` with ``--no-plots``, with its default plots and
   with ``--plots png,svg`` (each a fresh process: wall time of the whole command);
2. over HTTP against a real ``hitchfit serve`` (one worker process, SQLite, a fresh data
   directory per round): the nine uploads and ``POST /fits`` until ``GET /fits/{id}`` says
   ``succeeded``; then the first PNG of ``links.plots`` (drawn on this request), the same PNG
   again (from the cache), and every other PNG one after the other (each drawn on its request).

Prints the times (best of ``--repeat`` rounds, wall time; the machine is shared) and the ratios
the targets are stated in: upload -> succeeded against the CLI without plots, the first PNG
against the CLI without plots, and the mean time of a plot drawn on demand against the time per
plot the CLI spends drawing.

Run: ``.venv/bin/python bench/bench_plots.py [--repeat 2]``
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
from bench_service import _start_server, _wait


def _cli(runs_dir: Path, out: Path, flags: list[str]) -> float:
    exe = Path(sys.executable).with_name("hitchfit")
    shutil.rmtree(out, ignore_errors=True)
    t0 = time.perf_counter()
    subprocess.run([str(exe), "fit", str(runs_dir), "--out", str(out), "--quiet", *flags],
                   check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def _http_round(root: Path, files: list[Path]) -> dict[str, float]:
    data = root / "data"
    shutil.rmtree(data, ignore_errors=True)
    data.mkdir()
    proc, url = _start_server(data, 1)
    try:
        api = httpx.Client(base_url=url, timeout=300)
        t0 = time.perf_counter()
        run_ids = []
        for path in files:
            r = api.post("/runs", files={"files": (path.name, path.read_bytes())})
            r.raise_for_status()
            run_ids.append(r.json()["id"])
        r = api.post("/fits", json={"run_ids": run_ids, "pso": {"seed": 0}})
        r.raise_for_status()
        fit = _wait(api, r.json()["id"])
        succeeded = time.perf_counter() - t0
        pngs = [p for p in fit["links"]["plots"] if p.endswith(".png")]
        times = []
        for i, link in enumerate([pngs[0], pngs[0], *pngs[1:]]):
            t1 = time.perf_counter()
            api.get(link).raise_for_status()
            times.append(time.perf_counter() - t1)
            if i == 0:
                first = times[0]
        return {"succeeded": succeeded, "first_png": first, "cached_png": times[1],
                "other_pngs": sum(times[2:]) / max(1, len(times) - 2), "n_png": len(pngs)}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            proc.kill()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2, help="rounds per measurement (best kept)")
    args = parser.parse_args()

    from model.reference import generate_dataset

    with tempfile.TemporaryDirectory(prefix="hitchfit-bench-plots-") as tmp:
        root = Path(tmp)
        runs_dir = root / "runs"
        generate_dataset(runs_dir, fmt="csv-native", interval_s=0.025)
        files = sorted(runs_dir.glob("BR*.csv"))
        help_text = subprocess.run([str(Path(sys.executable).with_name("hitchfit")), "fit",
                                    "--help"], capture_output=True, text=True).stdout
        variants = [("--no-plots", ["--no-plots"]), ("default plots", [])]
        if "--plots" in help_text.replace("--no-plots", ""):
            variants.append(("--plots png,svg", ["--plots", "png,svg"]))
        cli = {label: min(_cli(runs_dir, root / "out", flags) for _ in range(args.repeat))
               for label, flags in variants}
        n_cli_plots = len(list((root / "out" / "plots").glob("*.png")))
        rounds = [_http_round(root, files) for _ in range(args.repeat)]
    http = {k: min(r[k] for r in rounds) for k in rounds[0]}

    base = cli["--no-plots"]
    print("plots on demand: nine reference runs at 40 Hz, fit_runs defaults, seed 0; best of "
          f"{args.repeat}, wall time")
    print()
    print(f"{'':44}{'seconds':>10}{'ratio':>8}")
    for label, t in cli.items():
        print(f"{'CLI hitchfit fit ' + label:<44}{t:>10.2f}{t / base:>8.2f}")
    print(f"{'HTTP upload -> succeeded':<44}{http['succeeded']:>10.2f}"
          f"{http['succeeded'] / base:>8.2f}")
    print(f"{'HTTP first PNG':<44}{http['first_png']:>10.2f}{http['first_png'] / base:>8.2f}")
    print(f"{'HTTP the same PNG again':<44}{http['cached_png']:>10.3f}"
          f"{http['cached_png'] / base:>8.3f}")
    print(f"{'HTTP each other PNG (mean of ' + str(int(http['n_png']) - 1) + ')':<44}"
          f"{http['other_pngs']:>10.3f}{http['other_pngs'] / base:>8.3f}")
    print()
    per_plot = {label: (t - base) / max(1, n_cli_plots) for label, t in cli.items()
                if label != "--no-plots"}
    for label, t in per_plot.items():
        print(f"CLI time per plot ({label}, {n_cli_plots} plots): {t:.3f} s; a PNG drawn on "
              f"demand over HTTP: {http['other_pngs']:.3f} s (ratio "
              f"{http['other_pngs'] / t:.2f})")
    print("ratio: against the CLI with --no-plots (targets: upload -> succeeded <= 1.5, first "
          "PNG <= 0.5)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
