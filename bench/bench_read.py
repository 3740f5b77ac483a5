"""Read and write times of every run format for a 12 s, 1 kHz, 1000-channel run.

    .venv/bin/python bench/bench_read.py [--seconds 12] [--rate-hz 1000] [--channels 1000] [--repeat 2]

Writes the run in each format to a temporary directory, then prints per format: file size, write
time, ``read_raw`` time (best of ``--repeat``), ``read_run`` time, and for the CSVs the time of a
plain ``np.loadtxt`` of the same file and the ratio ``read_raw / np.loadtxt``.
"""

from __future__ import annotations

import argparse
import io
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _benchutil import best_time

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from model.formats import read_raw, read_run, write_run  # noqa: E402
from model.run import RawRun  # noqa: E402

FORMATS = [("csv-native", ".csv"), ("csv-converted", ".csv"), ("erd", ".erd"), ("vs32", ".vs"),
           ("vs64", ".vs"), ("mat", ".mat")]


def synthetic_run(seconds: float, rate_hz: float, n_channels: int, seed: int = 0) -> RawRun:
    """Channels as a solver writes them: smooth signals of every magnitude, some flat zeros."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * rate_hz)) + 1
    t = np.arange(n) / rate_hz
    freq = rng.uniform(0.05, 3.0, n_channels)
    scale = 10.0 ** rng.uniform(-4, 5, n_channels)
    phase = rng.uniform(0, 2 * np.pi, n_channels)
    data = scale * np.sin(2 * np.pi * freq * t[:, None] + phase) + rng.normal(0, 1e-3, (n, n_channels)) * scale
    data[:, rng.random(n_channels) < 0.15] = 0.0  # unused outputs stay at 0
    names = ["Vx", "Ax", "Fx_H", "Fz_H", "Pbk_Con", "Station"] + [f"Ch{j:05d}" for j in range(6, n_channels)]
    data[:, 0] = 80.0 - 20.0 * t / seconds
    units = ("km/h", "g", "N", "N", "MPa", "m") + ("-",) * (n_channels - 6)
    return RawRun("bench", "memory", tuple(names[:n_channels]), units[:n_channels], data, t)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=12.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--channels", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=2)
    args = ap.parse_args()
    raw = synthetic_run(args.seconds, args.rate_hz, args.channels)
    n, m = raw.data.shape
    print(f"run: {n} samples x {m} channels ({args.seconds:g} s at {args.rate_hz:g} Hz), "
          f"read best of {args.repeat}")
    header = (f"{'format':<14} {'size MB':>8} {'write s':>8} {'read_raw s':>10} {'read_run s':>10} "
              f"{'loadtxt s':>9} {'read/loadtxt':>12}")
    print(header)
    print("-" * len(header))
    with tempfile.TemporaryDirectory() as tmp:
        for fmt, suffix in FORMATS:
            path = Path(tmp) / f"bench_{fmt}{suffix}"
            t0 = time.perf_counter()
            files = write_run(raw, path, fmt)
            t_write = time.perf_counter() - t0
            size = sum(f.stat().st_size for f in files) / 1e6
            t_read, _ = best_time(lambda p=path: read_raw(p), args.repeat)
            t_run, _ = best_time(lambda p=path: read_run(p), 1)
            loadtxt = ratio = ""
            if fmt.startswith("csv"):
                data = path.read_bytes()
                t_lt, _ = best_time(lambda d=data: np.loadtxt(io.BytesIO(d), delimiter=",", skiprows=1), args.repeat)
                loadtxt, ratio = f"{t_lt:9.3f}", f"{t_read / t_lt:12.2f}"
            print(f"{fmt:<14} {size:8.1f} {t_write:8.2f} {t_read:10.3f} {t_run:10.3f} {loadtxt:>9} {ratio:>12}")
            for f in files:
                f.unlink()


if __name__ == "__main__":
    main()
