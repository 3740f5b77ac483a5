"""``hitchfit worker ADDRESS``: Dask worker processes for fits on a cluster.

A thin wrapper over ``dask worker`` (which it replaces: signals reach Dask directly) that sets
what a hitchfit worker process needs, as the local pool does for its processes: one thread per
worker process (a fit is CPU-bound numpy; threads would share one core's worth of the GIL),
BLAS threads 1 (a unit's arrays are small; more threads only compete with the other workers),
the matplotlib backend Agg (reports are drawn without a display), ``LOG_CFG`` at the bundled
no-op pyswarms logging config (as the container image sets it), glibc's malloc thresholds
(below), and the preload
:mod:`app.executors.dask`, which imports the fitting code (pyswarms under its logging guard)
before the first unit. TLS (``HITCHFIT_DASK_TLS_CA``/``_CERT``/``_KEY``) becomes Dask's TLS
options. Arguments after ``--`` go to ``dask worker`` as they are.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import sys
from pathlib import Path

from app.cli._args import positive_int

HELP = "start Dask worker processes that run hitchfit fits (a wrapper over 'dask worker')"

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
LOGGING_CONFIG = Path(__file__).resolve().parents[2] / "optim" / "pyswarms_logging.yaml"
MALLOC_MMAP = 32 << 20
MALLOC_TRIM = 2 * MALLOC_MMAP


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("address", metavar="ADDRESS",
                        help="the Dask scheduler, e.g. tcp://10.0.0.5:8786 (tls://... with TLS)")
    parser.add_argument("--nworkers", type=positive_int, default=1, metavar="N",
                        help="worker processes, one fit unit (load case) each at a time "
                        "(default 1; one per core is the most that helps)")
    parser.add_argument("--memory-limit", default="auto", metavar="LIMIT",
                        help="memory per worker process, as dask worker takes it (default auto)")
    parser.add_argument("--host", default=None,
                        help="address the workers listen on and advertise (default: Dask's "
                        "choice)")
    parser.add_argument("dask_args", nargs=argparse.REMAINDER, metavar="-- DASK_ARGS",
                        help="further arguments for 'dask worker'")


def command(args: argparse.Namespace, environ: dict[str, str] | None = None
            ) -> tuple[list[str], dict[str, str]]:
    """The ``dask worker`` command line and environment ``hitchfit worker`` runs."""
    env = dict(os.environ if environ is None else environ)
    env["MPLBACKEND"] = "Agg"
    for name in THREAD_VARS:
        env[name] = "1"
    # pyswarms configures logging from LOG_CFG each time it builds an optimiser: the bundled
    # config is a no-op (a file of the user's own is kept).
    env.setdefault("LOG_CFG", str(LOGGING_CONFIG))
    # Dask's nanny sets MALLOC_TRIM_THRESHOLD_=65536 unless the environment has one, and any
    # fixed threshold stops glibc adapting its mmap threshold: every large numpy temporary is
    # then mmapped and page-faulted afresh, which doubled a load case's fit (1.66 s against
    # 3.31 s, measured). These are glibc's own adapted ceilings: memory is still given back.
    # (65536 in our own environment is the nanny's too: a nanny in a parent process exports it.)
    if env.get("MALLOC_TRIM_THRESHOLD_") in (None, "", "65536"):
        env["MALLOC_TRIM_THRESHOLD_"] = str(MALLOC_TRIM)
    env.setdefault("MALLOC_MMAP_THRESHOLD_", str(MALLOC_MMAP))
    cmd = [sys.executable, "-m", "dask", "worker", args.address, "--nworkers", str(args.nworkers),
           "--nthreads", "1", "--memory-limit", str(args.memory_limit),
           "--preload", "app.executors.dask", "--no-dashboard"]
    if args.host:
        cmd += ["--host", args.host]
    tls = {"--tls-ca-file": env.get("HITCHFIT_DASK_TLS_CA"),
           "--tls-cert": env.get("HITCHFIT_DASK_TLS_CERT"),
           "--tls-key": env.get("HITCHFIT_DASK_TLS_KEY")}
    for flag, value in tls.items():
        if value:
            cmd += [flag, value]
    extra = list(args.dask_args or [])
    if extra[:1] == ["--"]:
        extra = extra[1:]
    return cmd + extra, env


def run(args: argparse.Namespace) -> int:
    if importlib.util.find_spec("distributed") is None:
        print("hitchfit worker: error: Dask is not installed here; install it with "
              "pip install 'hitchfit[dask]'", file=sys.stderr)
        return 2
    scheme, sep, rest = args.address.partition("://")
    if not sep or not rest or scheme not in ("tcp", "tls", "ucx", "ws", "wss"):
        print(f"hitchfit worker: error: expected a scheduler address such as "
              f"tcp://10.0.0.5:8786, got {args.address!r}", file=sys.stderr)
        return 2
    tls = [os.environ.get(f"HITCHFIT_DASK_TLS_{n}") for n in ("CA", "CERT", "KEY")]
    if any(tls) and not all(tls):
        print("hitchfit worker: error: TLS needs HITCHFIT_DASK_TLS_CA, HITCHFIT_DASK_TLS_CERT and "
              "HITCHFIT_DASK_TLS_KEY together", file=sys.stderr)
        return 2
    cmd, env = command(args)
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(cmd[0], cmd, env)
    return 0  # not reached
