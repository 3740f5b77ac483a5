"""Migrations create the schema the tables describe, on SQLite and PostgreSQL."""

from __future__ import annotations

from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect, text

from app.db import alembic_config, current_revision, make_engine, redacted_url, upgrade_database
from app.tables import Base


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config()).get_current_head()


def test_upgrade_head_creates_the_tables_the_models_describe(database_url):
    engine = make_engine(database_url)
    try:
        assert current_revision(engine) is None
        upgrade_database(engine)
        upgrade_database(engine)  # idempotent: a restarted server migrates again
        assert current_revision(engine) == head_revision()
        names = set(inspect(engine).get_table_names())
        assert {"runs", "run_files", "fits", "fit_runs", "alembic_version"} <= names
        with engine.connect() as conn:
            diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                    Base.metadata)
        assert diff == []
    finally:
        engine.dispose()


def test_sqlite_runs_in_wal_mode_with_foreign_keys(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'x' / 'h.db'}")
    try:
        with engine.connect() as conn:
            assert conn.execute(text("PRAGMA journal_mode")).scalar() == "wal"
            assert conn.execute(text("PRAGMA foreign_keys")).scalar() == 1
    finally:
        engine.dispose()


def test_redacted_url_hides_the_password():
    assert "secret" not in redacted_url("postgresql+psycopg://u:secret@h:5432/db")
