"""``hitchfit serve``: its options and where their defaults come from."""

from __future__ import annotations

from app.cli import build_parser


def test_serve_defaults_to_loopback_8000(monkeypatch):
    monkeypatch.delenv("HITCHFIT_HOST", raising=False)
    monkeypatch.delenv("HITCHFIT_PORT", raising=False)
    args = build_parser().parse_args(["serve"])
    assert (args.host, args.port, args.data_dir, args.workers) == ("127.0.0.1", 8000, None, None)


def test_serve_port_from_the_environment(monkeypatch):
    # The container sets HITCHFIT_PORT so that its HEALTHCHECK and `serve` agree.
    monkeypatch.setenv("HITCHFIT_PORT", "9123")
    args = build_parser().parse_args(["serve", "--host", "0.0.0.0"])
    assert (args.host, args.port) == ("0.0.0.0", 9123)
    args = build_parser().parse_args(["serve", "--port", "8001", "--data-dir", "d",
                                      "--workers", "2"])
    assert (args.port, args.data_dir, args.workers) == (8001, "d", 2)
