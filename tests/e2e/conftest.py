"""End-to-end fixtures: real ``hitchfit serve`` processes (see :mod:`live_server`)."""

from __future__ import annotations

import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "app"))

from live_server import Server, server_env  # noqa: E402


@pytest.fixture
def start_server(tmp_path: Path):
    """``start_server(data_dir=None, **env)`` -> a running :class:`Server`; all stopped after."""
    started: list[Server] = []

    def start(data_dir: Path | None = None, args: list[str] | None = None, **env: str) -> Server:
        data = data_dir or tmp_path / "data"
        work = tmp_path / "work"
        work.mkdir(exist_ok=True)
        server = Server(data_dir=data, workdir=work, env=server_env(data, **env),
                        args=list(args or []))
        started.append(server)
        return server.start()

    yield start
    for server in started:
        server.stop()


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory) -> Iterator[Server]:
    """One server for a whole module (tests that only need a live API)."""
    root = tmp_path_factory.mktemp("shared-server")
    (root / "work").mkdir()
    server = Server(data_dir=root / "data", workdir=root / "work",
                    env=server_env(root / "data", HITCHFIT_MAX_UPLOAD_MB="0.05"))
    server.start()
    yield server
    server.stop()
