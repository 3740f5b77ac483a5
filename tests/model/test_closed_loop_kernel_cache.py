"""The compiled loop kernel where the package cannot be written to (a container's read-only
install, a user without a home directory): it still runs, caches its compiled code in a writable
directory, a second process loads it from there instead of compiling, and no warning escapes.

Each case runs a fresh interpreter (``-W error``) on a copy of the ``model`` package whose
``__pycache__`` cannot be created (a file stands in its place) and whose ``HOME`` is not a
directory, so numba's own cache locations (next to the source, the user's cache directory) are
all unusable: without the module's choice of a cache directory numba refuses ``cache=True`` at
import.
"""

from __future__ import annotations

import json
import os
import shutil
import stat
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

SCRIPT = r"""
import json, sys
import numpy as np
from model import loop_kernel
from model.closed_loop import prepare_loop, simulate_loop
from model.hitch import get_model
from model.reference import simulate_braking
from model.run import build_run

runs = [build_run(r) for r in simulate_braking([(10000.0, 60.0)], interval_s=0.05)]
model = get_model("two-mode")
inp = prepare_loop(runs, model)
theta = np.zeros((2, model.n_params))
res = simulate_loop(inp, model, theta)
print(json.dumps({
    "file": loop_kernel.__file__,
    "caching": loop_kernel.CACHING,
    "cache_dir": loop_kernel.CACHE_DIR,
    "hits": sum(loop_kernel.run_chunk.stats.cache_hits.values()),
    "misses": sum(loop_kernel.run_chunk.stats.cache_misses.values()),
    "stable": bool(res.stable.all()),
    "final_speed": float(res.speed_mps[0, 0, -1]),
}))
"""


def _read_only_copy(tmp_path: Path) -> Path:
    pkg = tmp_path / "pkg"
    shutil.copytree(ROOT / "model", pkg / "model",
                    ignore=shutil.ignore_patterns("__pycache__", "*.pyc"))
    for d in [pkg / "model", *[p for p in (pkg / "model").rglob("*") if p.is_dir()]]:
        (d / "__pycache__").write_text("not a directory")
    for p in sorted(pkg.rglob("*"), reverse=True):
        p.chmod(p.stat().st_mode & ~(stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH))
    return pkg


def _run(pkg: Path, tmp: Path, home: Path, **extra: str) -> dict:
    env = {k: v for k, v in os.environ.items()
           if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME", "PYTHONPATH")}
    env.update(PYTHONPATH=str(pkg), TMPDIR=str(tmp), HOME=str(home), PYTHONDONTWRITEBYTECODE="1",
               **extra)
    done = subprocess.run([sys.executable, "-W", "error", "-c", SCRIPT], cwd=pkg, env=env,
                          capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    assert done.stderr == "", done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


@pytest.mark.slow
def test_kernel_caches_in_a_writable_directory_when_the_package_is_read_only(tmp_path):
    pkg = _read_only_copy(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    home = not_a_dir / "home"   # no home directory can be made here

    first = _run(pkg, tmp, home)
    assert Path(first["file"]).resolve().is_relative_to(pkg.resolve())  # the copy ran, not ours
    assert first["caching"] is True
    assert Path(first["cache_dir"]).resolve().is_relative_to(tmp.resolve())
    assert first["stable"] and 0.0 <= first["final_speed"] < 20.0
    assert first["misses"] >= 1 and first["hits"] == 0
    assert any(Path(first["cache_dir"]).rglob("*.nbi")), "nothing was cached"

    second = _run(pkg, tmp, home)   # a new process: loads the compiled kernel, compiles nothing
    assert second["hits"] >= 1 and second["misses"] == 0
    assert second["final_speed"] == first["final_speed"]
    assert not any((pkg / "model").rglob("*.nbi"))


@pytest.mark.slow
def test_a_numba_cache_dir_that_cannot_be_written_turns_caching_off_without_a_warning(tmp_path):
    pkg = _read_only_copy(tmp_path)
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    out = _run(pkg, tmp, not_a_dir / "home", NUMBA_CACHE_DIR=str(not_a_dir / "cache"))
    assert out["caching"] is False and out["cache_dir"] is None
    assert out["stable"] and out["hits"] == 0
    assert not any(tmp.rglob("*.nbi"))


def test_every_kind_of_loop_runs_one_compiled_specialisation():
    """Swarms and single particles, one block and a blend, a lag, load-transfer F_zh, rolling
    resistance and the measured replay all call the kernel with the same argument types: each
    new specialisation would cost a compilation in every process."""
    import numpy as np

    from model import loop_kernel
    from model.closed_loop import prepare_loop, replay_measured, simulate_loop
    from model.hitch import get_model
    from model.reference import simulate_braking
    from model.run import build_run

    runs = [build_run(r) for r in simulate_braking([(10000.0, 60.0), (20000.0, 80.0)],
                                                   interval_s=0.05)]
    for name, options, rolling in (("velocity", {}, False), ("two-mode", {}, True),
                                   ("lagged", {}, False),
                                   ("velocity", {"fz_source": "load-transfer"}, True)):
        model = get_model(name, **options)
        inp = prepare_loop(runs, model, rolling_resistance=rolling)
        for P in (1, 3):
            theta = np.zeros((P, model.n_params))
            if model.uses_load_transfer:
                theta[:, -1] = 1.0
            simulate_loop(inp, model, theta)
    replay_measured(runs)
    assert len(loop_kernel.run_chunk.signatures) == 1


def _loop_in_worker(theta_rows):
    import numpy as np

    from model.closed_loop import prepare_loop, simulate_loop
    from model.hitch import get_model
    from model.reference import simulate_braking
    from model.run import build_run

    runs = [build_run(r) for r in simulate_braking([(20000.0, 80.0)], interval_s=0.05)]
    model = get_model("two-mode")
    res = simulate_loop(prepare_loop(runs, model), model, np.asarray(theta_rows))
    return res.speed_mps, res.hitch_fx_N, res.reason


@pytest.mark.slow
def test_the_kernel_in_process_pool_workers_and_threads_gives_the_callers_result():
    """Spawned worker processes (as a process pool or a Dask worker starts them) each load the
    compiled kernel themselves; threads share one (it releases the GIL); the results are the
    caller's, particle by particle."""
    import concurrent.futures as cf
    import multiprocessing as mp

    import numpy as np

    from model.hitch import get_model

    model = get_model("two-mode")
    rng = np.random.default_rng(4)
    theta = rng.normal(0.0, 50.0, (4, model.n_params))
    here = _loop_in_worker(theta)
    chunks = [theta[:2], theta[2:]]
    with cf.ProcessPoolExecutor(2, mp_context=mp.get_context("spawn")) as pool:
        spawned = list(pool.map(_loop_in_worker, chunks))
    with cf.ThreadPoolExecutor(2) as pool:
        threaded = list(pool.map(_loop_in_worker, chunks))
    for results in (spawned, threaded):
        for i, part in enumerate(np.concatenate([r[i] for r in results]) for i in range(3)):
            np.testing.assert_array_equal(part, here[i])
