"""Settings from HITCHFIT_* variables, and the embedded defaults."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import ValidationError

from app.settings import Settings, get_settings


def test_defaults_keep_everything_in_the_data_dir(monkeypatch, tmp_path):
    for name in ("HITCHFIT_DATA_DIR", "HITCHFIT_DATABASE_URL", "HITCHFIT_API_KEY",
                 "HITCHFIT_CORS_ORIGINS", "HITCHFIT_WORKERS"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.chdir(tmp_path)
    s = Settings()
    assert s.data_dir == Path("hitchfit-data")
    assert s.resolved_database_url == f"sqlite:///{tmp_path / 'hitchfit-data' / 'hitchfit.db'}"
    assert s.api_key is None
    assert s.cors_origins == []
    assert s.workers >= 1


def test_environment_overrides(monkeypatch, tmp_path):
    monkeypatch.setenv("HITCHFIT_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.setenv("HITCHFIT_DATABASE_URL", "postgresql+psycopg://u:secret@db:5432/hf")
    monkeypatch.setenv("HITCHFIT_API_KEY", "k3y")
    monkeypatch.setenv("HITCHFIT_MAX_UPLOAD_MB", "2.5")
    monkeypatch.setenv("HITCHFIT_WORKERS", "3")
    monkeypatch.setenv("HITCHFIT_MAX_FIT_WORK", "1e6")
    monkeypatch.setenv("HITCHFIT_CORS_ORIGINS", "https://a.example, https://b.example")
    s = Settings()
    assert s.data_dir == tmp_path / "d"
    assert s.resolved_database_url == "postgresql+psycopg://u:secret@db:5432/hf"
    assert s.api_key.get_secret_value() == "k3y"
    assert "k3y" not in repr(s)
    assert s.max_upload_bytes == int(2.5 * 1024 * 1024)
    assert s.workers == 3
    assert s.max_fit_work == 1e6
    assert s.cors_origins == ["https://a.example", "https://b.example"]


def test_cors_origins_also_as_json(monkeypatch):
    monkeypatch.setenv("HITCHFIT_CORS_ORIGINS", '["https://a.example"]')
    assert Settings().cors_origins == ["https://a.example"]


def test_invalid_values_are_refused(monkeypatch):
    monkeypatch.setenv("HITCHFIT_WORKERS", "0")
    with pytest.raises(ValidationError, match="workers"):
        Settings()


def test_get_settings_is_cached_until_cleared(monkeypatch):
    get_settings.cache_clear()
    monkeypatch.setenv("HITCHFIT_MAX_RUNS_PER_FIT", "7")
    try:
        first = get_settings()
        monkeypatch.setenv("HITCHFIT_MAX_RUNS_PER_FIT", "8")
        assert get_settings() is first and first.max_runs_per_fit == 7
        get_settings.cache_clear()
        assert get_settings().max_runs_per_fit == 8
    finally:
        get_settings.cache_clear()
