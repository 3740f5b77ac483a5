"""``hitchfit serve``: its options and where their defaults come from."""

from __future__ import annotations

import pytest

from app.cli import build_parser, main
from app.settings import get_settings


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


@pytest.mark.parametrize("argv, words", [
    (["serve", "--port", "99999"], ["--port", "65535"]),
    (["serve", "--workers", "0"], ["--workers", ">= 1"]),
])
def test_bad_serve_arguments_exit_2(capsys, argv, words):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    for word in words:
        assert word in err


def test_a_bad_port_variable_only_concerns_serve(monkeypatch, capsys):
    monkeypatch.setenv("HITCHFIT_PORT", "eighty")
    assert build_parser().parse_args(["models"]).command == "models"
    with pytest.raises(SystemExit):
        build_parser().parse_args(["serve"])
    assert "argument --port: expected a TCP port number, got 'eighty'" in capsys.readouterr().err


def test_invalid_settings_are_a_clean_error_naming_the_variable(monkeypatch, capsys):
    monkeypatch.setenv("HITCHFIT_WORKERS", "0")
    monkeypatch.setenv("HITCHFIT_MAX_UPLOAD_MB", "lots")
    monkeypatch.setenv("HITCHFIT_LOG_LEVEL", "loud")
    try:
        assert main(["serve", "--port", "8999"]) == 2
    finally:
        get_settings.cache_clear()
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert "HITCHFIT_WORKERS='0'" in err and "HITCHFIT_MAX_UPLOAD_MB='lots'" in err
    assert "HITCHFIT_LOG_LEVEL='loud'" in err
