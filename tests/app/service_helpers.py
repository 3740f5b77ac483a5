"""Helpers of the service tests: runs in real TruckSim formats, uploads, the blob store, the
console script, PostgreSQL schemas and the outside tools some tests need.

Imported by ``tests/app`` and ``tests/e2e`` (a module name of its own, so it never collides with
another directory's ``conftest``).
"""

from __future__ import annotations

import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from report_check import assert_valid_report
from sqlalchemy import create_engine, make_url, text

from model.formats import write_run
from model.run import RawRun, run_from_arrays

DEFAULT_PG = "postgresql+psycopg://postgres@127.0.0.1:5432/test"
_pg_state: dict[str, object] = {}


def postgres_base_url() -> str:
    return os.environ.get("HITCHFIT_TEST_POSTGRES_URL", DEFAULT_PG)


def postgres_available() -> tuple[bool, str]:
    if "ok" not in _pg_state:
        url = make_url(postgres_base_url()).update_query_dict({"connect_timeout": "3"})
        try:
            engine = create_engine(url)
            with engine.connect() as conn:
                conn.execute(text("SELECT 1"))
            engine.dispose()
            _pg_state.update(ok=True, why="")
        except Exception as exc:  # any failure to connect means "not reachable"
            _pg_state.update(ok=False, why=f"{type(exc).__name__}: {exc}")
    return bool(_pg_state["ok"]), str(_pg_state["why"])


def require_postgres() -> None:
    ok, why = postgres_available()
    if ok:
        return
    if os.environ.get("HITCHFIT_REQUIRE_POSTGRES") == "1":
        pytest.fail(f"PostgreSQL at {postgres_base_url()} is required but unreachable: {why}")
    pytest.skip(f"PostgreSQL at {postgres_base_url()} unreachable: {why}")


def postgres_schema_url(prefix: str = "hitchfit_test") -> Iterator[str]:
    """A fresh schema of the PostgreSQL server as a URL (``search_path``), dropped afterwards."""
    require_postgres()
    schema = f"{prefix}_{uuid.uuid4().hex[:12]}"
    base = make_url(postgres_base_url())
    admin = create_engine(base)
    with admin.begin() as conn:
        conn.execute(text(f'CREATE SCHEMA "{schema}"'))
    try:
        yield base.update_query_dict({"options": f"-csearch_path={schema}"}).render_as_string(
            hide_password=False)
    finally:
        with admin.begin() as conn:
            conn.execute(text(f'DROP SCHEMA IF EXISTS "{schema}" CASCADE'))
        admin.dispose()


def require_tool(names: tuple[str, ...], why_missing: str, require_var: str) -> str:
    """The path of the first of ``names`` on PATH; else skip, or fail when ``require_var`` is 1
    (CI installs the tool and sets it, so those tests cannot silently skip there)."""
    for name in names:
        found = shutil.which(name)
        if found:
            return found
    if os.environ.get(require_var) == "1":
        pytest.fail(f"{why_missing}, and {require_var}=1 requires it")
    pytest.skip(why_missing)


def require_module(name: str, why_missing: str, require_var: str = "HITCHFIT_REQUIRE_DASK"):
    """The module ``name``; else skip, or fail when ``require_var`` is 1 (CI installs it with
    the test extra and sets it, so those tests cannot silently skip there)."""
    import importlib

    try:
        return importlib.import_module(name)
    except ImportError:
        if os.environ.get(require_var) == "1":
            pytest.fail(f"{why_missing}, and {require_var}=1 requires it")
        pytest.skip(why_missing)


def require_distributed():
    """``distributed`` (Dask), as :func:`require_module` asks for it: the Dask tests skip
    without it, or fail where ``HITCHFIT_REQUIRE_DASK=1`` (CI)."""
    return require_module("distributed",
                          "dask[distributed] is not installed (pip install -e '.[dask]')")


def free_port() -> int:
    """A TCP port free on 127.0.0.1 now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def hitchfit_exe() -> str:
    """The installed ``hitchfit`` console script (beside this interpreter, else on PATH)."""
    beside = Path(sys.executable).with_name("hitchfit")
    found = str(beside) if beside.exists() else shutil.which("hitchfit")
    if not found:
        pytest.fail("the hitchfit console script is not installed (pip install -e .)")
    return found


def synthetic_run(name: str, payload_kg: float, speed_kmh: float, *, dt: float = 0.05,
                  duration_s: float = 8.0, seed: int = 0):
    """A braking run whose F_xh follows thesis Eq. 5 with plausible coefficients plus noise.

    Small (160 samples) so that fits over HTTP take a fraction of a second.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration_s, dt)
    onset = 1.0
    ramp = np.clip((t - onset) / 0.5, 0.0, 1.0)
    v = np.empty_like(t)
    v[0] = speed_kmh / 3.6
    decel = 0.5 * 9.80665 * ramp
    for i in range(1, t.size):
        v[i] = max(0.0, v[i - 1] - decel[i] * dt)
    a = np.gradient(v, t)
    x = np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * dt)])
    m2 = 8000.0 + payload_kg
    fz = 0.48 * m2 * 9.80665 - 0.2 * m2 * a
    brake = 0.9 * ramp * (v > 0)
    fx = (-30.0 * v + 0.45 * m2 * a + 2.0 * x - 0.01 * fz - 4000.0 * brake - 500.0
          + rng.normal(0.0, 50.0, t.size))
    channels = {"Vx": v * 3.6, "Ax": a / 9.80665, "Fx_H": fx, "Fz_H": fz, "Pbk_Con": brake,
                "Station": 100.0 + x}
    return run_from_arrays(name, t, channels)


def write_synthetic(directory: Path, name: str, payload_kg: float, speed_kmh: float,
                    fmt: str = "csv-native", **kwargs) -> list[Path]:
    """Write a synthetic run in ``fmt``; returns the files (primary first)."""
    run = synthetic_run(name, payload_kg, speed_kmh, **kwargs)
    suffix = {"csv-native": ".csv", "csv-converted": ".csv", "erd": ".erd", "vs32": ".vs",
              "vs64": ".vs", "mat": ".mat"}[fmt]
    directory.mkdir(parents=True, exist_ok=True)
    return write_run(run.raw, directory / f"{name}{suffix}", fmt)


def run_files_in(root: Path):
    """``make(name, payload_kg, speed_kmh, fmt, **kwargs)`` -> list of (filename, bytes): a
    synthetic run written in ``fmt`` under a fresh directory of ``root``."""

    def make(name: str = "BR10060", payload_kg: float = 10000, speed_kmh: float = 60,
             fmt: str = "csv-native", **kwargs) -> list[tuple[str, bytes]]:
        paths = write_synthetic(root / uuid.uuid4().hex[:8], name, payload_kg, speed_kmh, fmt,
                                **kwargs)
        return [(p.name, p.read_bytes()) for p in paths]

    return make


def upload(client, files: list[tuple[str, bytes]], **form):
    """POST /runs with ``files`` as multipart field ``files``."""
    parts = [("files", (name, data, "application/octet-stream")) for name, data in files]
    return client.post("/runs", files=parts, data={k: str(v) for k, v in form.items()})


# -- fits ------------------------------------------------------------------------------------

LONG_FIT = {"model": "lagged", "pso": {"particles": 200, "iterations": 10000, "restarts": 1,
                                       "ftol": 0, "stall_iterations": 10000},
            "cross_validate": False, "compare": []}
"""A fit long enough to be caught running, and never stopping early by itself (the tests that
start it cancel it, shut its server down or kill it)."""

QUICK_FIT = {"model": "velocity", "compare": [], "cross_validate": False,
             "pso": {"particles": 8, "iterations": 10, "restarts": 1, "seed": 2}}
"""A fit over in a moment."""

FEW_SECONDS_FIT = {"model": "velocity", "compare": ["legacy"], "cross_validate": True,
                   "pso": {"particles": 40, "iterations": 10000, "restarts": 3, "seed": 5,
                           "ftol": 0, "stall_iterations": 10000}}
"""A fit that lasts a few seconds (about 4 s on an idle two-core machine; 10000 is the service's iteration cap) and then succeeds: its
swarms cannot stop early, so its length is set by the iteration count, not by how fast the
engine evaluates a linear model (its cost no longer grows with the samples); long enough to see
progress between 0 and 1, or to kill a worker or the scheduler in the middle of it."""

FINISHED = ("succeeded", "failed", "cancelled")


def wait_for_fit(client, fit_id: str, statuses=FINISHED, timeout_s: float = 120.0,
                 poll_s: float = 0.1) -> dict:
    """Poll ``GET /fits/{id}`` (TestClient or httpx) until its status is one of ``statuses``.

    A succeeded fit's report, as ``GET /fits/{id}`` and ``GET /fits/{id}/report`` serve it, must
    validate against the published report schema.
    """
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/fits/{fit_id}").json()
        if body["status"] in statuses:
            if body["status"] == "succeeded":
                assert_valid_report(body["report"], f"GET /fits/{fit_id} report")
                served = client.get(f"/fits/{fit_id}/report", params={"format": "json"})
                if served.status_code == 200:  # (tests that delete the files expect a 404)
                    assert_valid_report(served.json(), f"GET /fits/{fit_id}/report")
            return body
        if time.monotonic() > deadline:
            pytest.fail(f"fit {fit_id} still {body['status']} after {timeout_s} s: {body}")
        time.sleep(poll_s)


def stray_files(data_dir: Path) -> list[str]:
    """Every file in the blob store (temporary files included)."""
    root = data_dir / "blobs"
    if not root.exists():
        return []
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# -- every bad-input case of the foundation issue, as uploads ----------------------------------

def _csv_lines(run_files, **kw) -> list[str]:
    (_, data), = run_files(**kw)
    return data.decode().splitlines(keepends=True)


def _mutate_csv(run_files, line_no: int, fn) -> bytes:
    lines = _csv_lines(run_files)
    lines[line_no - 1] = fn(lines[line_no - 1])
    return "".join(lines).encode()


def _raw_with_units(units: dict[str, str]) -> RawRun:
    raw = synthetic_run("BR10060", 10000, 60).raw
    return RawRun(source="BR10060.erd", format="erd", names=raw.names,
                  units=tuple(units.get(n, u) for n, u in zip(raw.names, raw.units, strict=True)),
                  data=raw.data, time_s=raw.time_s)


def bad_cases(run_files, tmp_path) -> dict[str, tuple[list[tuple[str, bytes]], list[str]]]:
    """name -> (files, words the problem's detail must contain)."""
    cases: dict[str, tuple[list[tuple[str, bytes]], list[str]]] = {}
    cases["empty file"] = ([("BR10060.csv", b"")], ["BR10060.csv", "empty"])
    cases["unknown format"] = ([("notes.csv", b"just some notes\nnothing numeric here\n")],
                               ["notes.csv"])
    cases["ragged row"] = ([("BR10060.csv", _mutate_csv(
        run_files, 7, lambda s: s.rsplit(",", 1)[0] + "\n"))], ["BR10060.csv", "line 7"])
    cases["non-numeric cell"] = ([("BR10060.csv", _mutate_csv(
        run_files, 9, lambda s: s.replace(", ", ", abc, ", 1).rsplit(",", 1)[0] + "\n"))],
        ["BR10060.csv", "line 9"])
    lines = _csv_lines(run_files)
    header = lines[0].strip().split(",")
    fx = header.index("Fx_H")

    def set_cell(line: str, col: int, value: str) -> str:
        cells = line.rstrip("\n").split(", ")
        cells[col] = value
        return ", ".join(cells) + "\n"

    nan_lines = list(lines)
    nan_lines[30] = set_cell(nan_lines[30], fx, "nan")
    cases["NaN in a used channel"] = ([("BR10060.csv", "".join(nan_lines).encode())],
                                      ["BR10060.csv", "Fx_H"])
    back = list(lines)
    back[20], back[21] = set_cell(back[20], 0, "0.95"), set_cell(back[21], 0, "0.9")
    cases["time not increasing"] = ([("BR10060.csv", "".join(back).encode())],
                                    ["BR10060.csv", "increasing"])
    jitter = list(lines)
    jitter[40] = set_cell(jitter[40], 0, "1.9875")
    cases["time not uniform"] = ([("BR10060.csv", "".join(jitter).encode())],
                                 ["BR10060.csv", "uniform"])
    cases["too few samples"] = ([("BR10060.csv", "".join(lines[:6]).encode())],
                                ["BR10060.csv", "samples"])

    erd = run_files(fmt="erd")
    cases["bin not whole records"] = ([erd[0], (erd[1][0], erd[1][1][:-2])],
                                      ["BR10060", "record"])
    cases["ERD without its .bin"] = ([erd[0]], ["BR10060.erd", ".bin"])
    vs = run_files(fmt="vs32")
    vsb = bytearray(vs[1][1])
    vsb[20:24] = (7).to_bytes(4, "little")
    cases["vsb header disagrees with vs"] = ([vs[0], (vs[1][0], bytes(vsb))], ["BR10060"])
    cases["VS without its .vsb"] = ([vs[0]], ["BR10060.vs", ".vsb"])
    cases["mismatched pair"] = ([erd[0], vs[1]], ["BR10060.erd", "mismatched"])
    cases["two runs at once"] = ([run_files("BR10060")[0], ("BR10080.csv",
                                  run_files("BR10080", 10000, 80)[0][1])], ["mismatched"])
    (tmp_path / "u").mkdir(exist_ok=True)
    paths = write_run(_raw_with_units({"Vx": "furlong"}), tmp_path / "u" / "BR10060.erd",
                      "erd")
    cases["unknown unit"] = ([(p.name, p.read_bytes()) for p in paths],
                             ["BR10060.erd", "furlong", "Vx"])
    return cases


CASE_NAMES = ["empty file", "unknown format", "ragged row", "non-numeric cell",
              "NaN in a used channel", "time not increasing", "time not uniform",
              "too few samples", "bin not whole records", "ERD without its .bin",
              "vsb header disagrees with vs", "VS without its .vsb", "mismatched pair",
              "two runs at once", "unknown unit"]
