"""Helpers shared by the benchmark scripts of this directory (imported as ``_benchutil``: the
scripts run as ``python bench/NAME.py``, which puts this directory first on ``sys.path``).

Imports nothing heavy: :func:`limit_blas_threads` must run before numpy is imported.
"""

from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable, Sequence
from typing import TypeVar

T = TypeVar("T")

_BLAS_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads(argv: Sequence[str] | None = None) -> str:
    """Set the BLAS thread count from ``--threads N`` in ``argv`` (default ``sys.argv``), else 1.

    BLAS reads its thread count when numpy is imported, so call this first; the machine is
    shared, so one thread is the default. Returns the count set.
    """
    args = list(sys.argv[1:] if argv is None else argv)
    threads = args[args.index("--threads") + 1] if "--threads" in args[:-1] else "1"
    for var in _BLAS_VARS:
        os.environ[var] = threads
    return threads


def best_time(fn: Callable[[], T], repeat: int) -> tuple[float, T]:
    """Best wall time (s) of ``repeat`` calls of ``fn`` (at least one), and the last call's result."""
    best = float("inf")
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t0)
    return best, result
