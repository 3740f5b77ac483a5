"""``hitchfit serve``: the REST service on uvicorn, with the embedded defaults."""

from __future__ import annotations

import argparse
import os
import sys

from app.cli._args import port_arg, positive_int

HELP = "start the REST service (uvicorn; SQLite and files under ./hitchfit-data by default)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--host", default=os.environ.get("HITCHFIT_HOST", "127.0.0.1"),
                        help="interface to listen on (default 127.0.0.1; 0.0.0.0 for all)")
    # A string default goes through type= like a command-line value: a bad HITCHFIT_PORT is an
    # argument error of serve, not a crash of every sub-command while the parser is built.
    parser.add_argument("--port", type=port_arg, default=os.environ.get("HITCHFIT_PORT", "8000"),
                        help="TCP port (default 8000, or $HITCHFIT_PORT)")
    parser.add_argument("--data-dir", default=None,
                        help="data directory (default $HITCHFIT_DATA_DIR or ./hitchfit-data)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="fit worker processes (default $HITCHFIT_WORKERS or one per core, "
                        "up to 4)")
    parser.add_argument("--dask-scheduler", default=None, metavar="ADDRESS",
                        help="run fits on the Dask cluster of this scheduler, e.g. "
                        "tcp://10.0.0.5:8786 (default $HITCHFIT_DASK_SCHEDULER; unset: local "
                        "worker processes)")
    parser.add_argument("--log-level", default=None,
                        choices=["critical", "error", "warning", "info", "debug"],
                        help="uvicorn log level (default info)")


def run(args: argparse.Namespace) -> int:
    import uvicorn
    from pydantic import ValidationError

    if args.data_dir:
        os.environ["HITCHFIT_DATA_DIR"] = args.data_dir
    if args.workers is not None:
        os.environ["HITCHFIT_WORKERS"] = str(args.workers)
    if args.dask_scheduler:
        os.environ["HITCHFIT_DASK_SCHEDULER"] = args.dask_scheduler

    from app.db import DatabaseUnreachable, check_reachable
    from app.errors import StartupRefused
    from app.main import create_app
    from app.settings import get_settings
    from app.startup import hold_sqlite

    get_settings.cache_clear()
    try:
        settings = get_settings()
    except ValidationError as exc:
        for err in exc.errors():
            if not err["loc"]:  # a rule over several settings names them itself
                print(f"hitchfit serve: error: {err['msg']}", file=sys.stderr)
                continue
            name = "HITCHFIT_" + "_".join(str(p) for p in err["loc"]).upper()
            print(f"hitchfit serve: error: {name}={err.get('input')!r}: {err['msg']}",
                  file=sys.stderr)
        return 2
    try:
        # Before uvicorn: a lifespan that fails prints its whole traceback.
        check_reachable(settings.resolved_database_url)
    except DatabaseUnreachable as exc:
        print(f"hitchfit serve: error: {exc}\nhitchfit serve: {exc.hint}", file=sys.stderr)
        return 1
    try:
        # The same reason: a second server on one SQLite database is refused in the lifespan,
        # which would print the refusal under a traceback. The lifespan still takes the lock
        # for good (a server started between the two is refused there).
        probe = hold_sqlite(settings.resolved_database_url)
    except StartupRefused as exc:
        print(f"hitchfit serve: error: {exc}", file=sys.stderr)
        return 1
    if probe is not None:
        probe.close()
    uvicorn.run(create_app(settings), host=args.host, port=args.port,
                log_level=args.log_level or settings.log_level, **uvicorn_limits(settings))
    return 0


def uvicorn_limits(settings) -> dict:
    """The keywords of ``uvicorn.run`` that bound what clients can hold (``HITCHFIT_*``)."""
    return {
        # h11, whether or not httptools is installed: only h11 bounds the request head.
        "http": "h11",
        "h11_max_incomplete_event_size": settings.max_header_kb * 1024,
        "limit_concurrency": settings.limit_concurrency,
        "backlog": settings.backlog,
        "timeout_keep_alive": settings.timeout_keep_alive_s,
        "proxy_headers": False,
    }
