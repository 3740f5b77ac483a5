"""``hitchfit serve`` as started from a shell: an unreachable database is a two-line error, and
the uvicorn limits (concurrency, request head size, keep-alive, backlog) come from settings."""

from __future__ import annotations

import contextlib
import socket
import subprocess

import pytest
from live_server import free_port, server_env
from service_helpers import hitchfit_exe

from app.cli.serve import uvicorn_limits
from app.settings import Settings

pytestmark = pytest.mark.e2e


def serve(tmp_path, **env) -> subprocess.CompletedProcess:
    return subprocess.run([hitchfit_exe(), "serve", "--port", str(free_port())],
                          env=server_env(tmp_path / "data", **env), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)


def test_an_unreachable_database_is_two_lines_naming_host_and_port(tmp_path):
    port = free_port()  # nothing listens there
    done = serve(tmp_path, HITCHFIT_DATABASE_URL=f"postgresql+psycopg://fitter:Pa55-w0rd@"
                                                 f"127.0.0.1:{port}/hitchfit")
    assert done.returncode != 0
    err = done.stderr.strip().splitlines()
    assert 1 <= len(err) <= 2, done.stderr
    assert "Traceback" not in done.stderr and "Pa55-w0rd" not in done.stderr + done.stdout
    assert f"127.0.0.1:{port}" in err[0] and "refused" in err[0].lower()
    assert "HITCHFIT_DATABASE_URL" in err[-1] and "check" in err[-1]


def test_a_sqlite_database_that_cannot_be_opened_names_the_file(tmp_path):
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("a file where the database's directory should be")
    done = serve(tmp_path, HITCHFIT_DATABASE_URL=f"sqlite:///{blocker}/hitchfit.db")
    assert done.returncode != 0
    assert "Traceback" not in done.stderr
    assert len(done.stderr.strip().splitlines()) <= 2, done.stderr
    assert f"{blocker}" in done.stderr and "writable" in done.stderr


def _connect(port: int) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=30)
    return sock


def _response_head(sock: socket.socket) -> bytes:
    data = b""
    while b"\r\n\r\n" not in data:
        chunk = sock.recv(65536)
        if not chunk:
            break
        data += chunk
    return data


def test_connections_over_the_concurrency_limit_get_503(start_server):
    server = start_server(HITCHFIT_LIMIT_CONCURRENCY="3")
    slow = []
    try:
        for _ in range(3):  # clients that never finish their headers hold their connection
            sock = _connect(server.port)
            sock.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\n")
            slow.append(sock)
        late = _connect(server.port)
        late.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n")
        head = _response_head(late)
        late.close()
        assert head.startswith(b"HTTP/1.1 503"), head
    finally:
        for sock in slow:
            with contextlib.suppress(OSError):
                sock.close()
    with server.client() as client:  # once they are gone, the server answers again
        assert client.get("/health").status_code == 200


def test_a_request_head_over_the_limit_is_refused(start_server):
    server = start_server(HITCHFIT_MAX_HEADER_KB="4")
    with server.client() as client:
        assert client.get("/health", headers={"X-Pad": "a" * 3000}).status_code == 200
        sock = _connect(server.port)
        # A head still unfinished after 6 KiB: a client trickling headers is cut off there.
        sock.sendall(b"GET /health HTTP/1.1\r\nHost: x\r\nX-Pad: " + b"a" * 6000)
        head = _response_head(sock)
        sock.close()
        assert head.startswith(b"HTTP/1.1 400"), head


def test_the_uvicorn_keywords_follow_the_settings():
    limits = uvicorn_limits(Settings(limit_concurrency=7, backlog=64, timeout_keep_alive_s=2,
                                     max_header_kb=8))
    assert limits == {"http": "h11", "h11_max_incomplete_event_size": 8192,
                      "limit_concurrency": 7, "backlog": 64, "timeout_keep_alive": 2,
                      "proxy_headers": False}
    defaults = uvicorn_limits(Settings())
    assert (defaults["limit_concurrency"], defaults["backlog"],
            defaults["timeout_keep_alive"], defaults["h11_max_incomplete_event_size"]) == \
        (200, 128, 5, 16384)
