"""Coverage-guided fuzzing of every run reader with atheris (libFuzzer), time-boxed per reader.

    .venv/bin/python bench/fuzz_readers.py --minutes 2 [--reader csv|erd|vs|mat|mf4 ...] [--out DIR]

Needs the ``fuzz`` extra (``pip install -e ".[fuzz]"``). Not part of pytest: it runs for as long
as it is told and prints a table: per reader the seconds run, the executions, the corpus size and
the crashes (inputs saved under ``--out``, default a temporary directory, as ``crash-*``).

What an upload does is what is fuzzed: :func:`model.formats.detect_format`, ``read_raw_files`` and
``read_run_files`` (which builds the run); anything but :class:`model.errors.RunFormatError` out
of them is a crash. A pair format (ERD, VS) is fuzzed as one input: a 4-byte little-endian length,
the header file, then the data file, so that both halves and their agreement are mutated.

The seed corpus is made by hitchfit's own writers (random channels, units, lengths; the reference
run's channels) plus the small real samples of ``../shared/samples`` where present (an ERD's
``.bin`` cut to its first records: the real ones are megabytes). Each reader runs in a process of
its own, because libFuzzer ends the process when it stops.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SAMPLES = ROOT.parent / "shared" / "samples"
READERS = ("csv", "erd", "vs", "mat", "mf4")
_PAIR = {"erd": (".erd", ".bin"), "vs": (".vs", ".vsb")}


def pack_pair(header: bytes, data: bytes) -> bytes:
    """One fuzz input for a pair format: length of the header, the header, the data file."""
    return struct.pack("<I", len(header)) + header + data


def unpack_pair(blob: bytes) -> tuple[bytes, bytes]:
    if len(blob) < 4:
        return blob, b""
    n = struct.unpack_from("<I", blob)[0]
    return blob[4:4 + n], blob[4 + n:]


def files_of(reader: str, blob: bytes) -> dict[str, bytes]:
    """The upload a fuzz input stands for."""
    if reader in _PAIR:
        header, data = unpack_pair(blob)
        head_suffix, data_suffix = _PAIR[reader]
        return {f"run{head_suffix}": header, f"run{data_suffix}": data}
    return {f"run.{reader}": blob}


def seed_corpus(reader: str, directory: Path, n_random: int = 24) -> int:
    """Write the seed inputs of ``reader`` into ``directory``; returns how many."""
    import numpy as np

    from model.formats import write_run
    from model.run import DEFAULT_CHANNELS, RawRun

    formats = {"csv": ["csv-native", "csv-converted"], "erd": ["erd"], "vs": ["vs32", "vs64"],
               "mat": ["mat"], "mf4": ["mdf4"]}[reader]
    suffix = {"csv": ".csv", "erd": ".erd", "vs": ".vs", "mat": ".mat", "mf4": ".mf4"}[reader]
    rng = np.random.default_rng(18)
    units = ["km/h", "g", "N", "kN", "MPa", "m", None]
    seeds: list[bytes] = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(n_random):
            fmt = formats[k % len(formats)]
            if k % 3 == 0:
                names = tuple(DEFAULT_CHANNELS.values())
            else:
                names = tuple(f"C{j}_{k}" for j in range(int(rng.integers(1, 6))))
            n = int(rng.integers(2, 40))
            unit = tuple(units[int(rng.integers(len(units)))] if reader in (*_PAIR, "mf4")
                         else None for _ in names)
            scale = 10.0 ** rng.integers(-3, 6, size=len(names))
            raw = RawRun("seed", "memory", names, unit, rng.normal(size=(n, len(names))) * scale,
                         float(rng.integers(0, 3)) + np.arange(n) * 0.025, title=f"seed {k}")
            paths = write_run(raw, Path(tmp) / f"s{k}{suffix}", fmt)
            blobs = [p.read_bytes() for p in paths]
            seeds.append(pack_pair(*blobs) if reader in _PAIR else blobs[0])
    seeds += _sample_seeds(reader)
    directory.mkdir(parents=True, exist_ok=True)
    for k, blob in enumerate(seeds):
        (directory / f"seed-{k:03d}").write_bytes(blob)
    return len(seeds)


def _sample_seeds(reader: str, limit: int = 1 << 16) -> list[bytes]:
    if not SAMPLES.is_dir():
        return []
    out: list[bytes] = []
    if reader == "csv":
        out = [p.read_bytes()[:limit] for p in sorted(SAMPLES.rglob("*.csv"))]
    elif reader in _PAIR:
        head_suffix, data_suffix = _PAIR[reader]
        for header in sorted(SAMPLES.rglob(f"*{head_suffix}")):
            data_path = header.with_suffix(data_suffix)
            if not data_path.is_file():
                continue
            text, data = header.read_bytes(), data_path.read_bytes()
            if reader == "erd":  # keep whole records: RECBYTES is the fourth number of line 2
                line2 = text.split(b"\n", 2)[1].split(b",")
                recbytes = int(line2[3])
                data = data[:max(1, 4096 // recbytes) * recbytes]
            else:
                data = data[:limit]
            out.append(pack_pair(text, data))
    return out


def _worker(reader: str, corpus: Path, artifacts: Path, seconds: int) -> None:
    import atheris

    with atheris.instrument_imports(include=["model"]):
        from model.errors import RunFormatError
        from model.formats import detect_format, read_raw_files, read_run_files

    def one_input(blob: bytes) -> None:
        files = files_of(reader, blob)
        for step in (detect_format, read_raw_files, read_run_files):
            with contextlib.suppress(RunFormatError):
                step(files)

    atheris.Setup([sys.argv[0], str(corpus), f"-max_total_time={seconds}", "-print_final_stats=1",
                   f"-artifact_prefix={artifacts}/", "-rss_limit_mb=3072", "-timeout=20",
                   "-max_len=70000", "-close_fd_mask=1"], one_input)
    atheris.Fuzz()


def _run_reader(reader: str, seconds: int, out: Path) -> dict[str, object]:
    corpus, artifacts = out / reader / "corpus", out / reader / "crashes"
    artifacts.mkdir(parents=True, exist_ok=True)
    seeds = seed_corpus(reader, corpus)
    log = out / reader / "fuzz.log"
    t0 = time.perf_counter()
    crashes: list[str] = []
    executions = 0
    deadline = t0 + seconds
    # libFuzzer stops at the first crash: start again (the corpus it grew is kept) until time is up
    while time.perf_counter() < deadline - 1:
        left = max(1, int(deadline - time.perf_counter()))
        with log.open("ab") as fh:
            proc = subprocess.run(
                [sys.executable, __file__, "--worker", reader, "--corpus", str(corpus),
                 "--artifacts", str(artifacts), "--seconds", str(left)],
                stdout=fh, stderr=subprocess.STDOUT, cwd=ROOT, check=False,
                env={**os.environ, "PYTHONPATH": str(ROOT)},
            )
        text = log.read_text(errors="replace")
        runs = re.findall(r"stat::number_of_executed_units:\s*(\d+)", text)
        executions = sum(int(r) for r in runs)
        if proc.returncode == 0:
            break
        found = sorted(p.name for p in artifacts.iterdir())
        if found == crashes:  # a failure that left no input: nothing to learn by restarting
            break
        crashes = found
    return {"reader": reader, "seconds": round(time.perf_counter() - t0), "executions": executions,
            "seeds": seeds, "corpus": len(list(corpus.iterdir())), "crashes": crashes, "log": log}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=2.0, help="per reader (default 2)")
    ap.add_argument("--reader", action="append", choices=READERS, help="default: all")
    ap.add_argument("--out", type=Path, help="corpus and crash inputs (default: a temporary dir)")
    ap.add_argument("--worker", choices=READERS, help=argparse.SUPPRESS)
    ap.add_argument("--corpus", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--artifacts", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        _worker(args.worker, args.corpus, args.artifacts, args.seconds)
        return 0
    out = args.out or Path(tempfile.mkdtemp(prefix="hitchfit-fuzz-"))
    seconds = max(1, round(args.minutes * 60))
    print(f"fuzzing {', '.join(args.reader or READERS)} for {seconds} s each; inputs in {out}")
    print(f"{'reader':<8}{'seconds':>9}{'executions':>12}{'exec/s':>9}{'seeds':>7}{'corpus':>8}"
          f"{'crashes':>9}")
    total_crashes = 0
    for reader in args.reader or READERS:
        r = _run_reader(reader, seconds, out)
        rate = r["executions"] / max(1, r["seconds"])
        print(f"{reader:<8}{r['seconds']:>9}{r['executions']:>12}{rate:>9.0f}{r['seeds']:>7}"
              f"{r['corpus']:>8}{len(r['crashes']):>9}", flush=True)
        for name in r["crashes"]:
            print(f"    crash input: {out / reader / 'crashes' / name} (log: {r['log']})")
        total_crashes += len(r["crashes"])
    return 1 if total_crashes else 0


if __name__ == "__main__":
    sys.exit(main())
