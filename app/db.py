"""Database engine, sessions and migrations (SQLAlchemy 2, Alembic).

SQLite is the embedded default: WAL journal so that worker processes can write progress while the
server reads, a generous busy timeout for their short write transactions, foreign keys on.
PostgreSQL through ``postgresql+psycopg://``. The schema is created and upgraded by Alembic from
the migrations inside this package, so an installed hitchfit migrates its own database at start-up.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from sqlalchemy import Engine, create_engine, event, make_url, text
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session, sessionmaker

__all__ = [
    "MIGRATIONS_DIR",
    "DatabaseUnreachable",
    "check_reachable",
    "alembic_config",
    "current_revision",
    "make_engine",
    "make_sessionmaker",
    "redacted_url",
    "upgrade_database",
]

MIGRATIONS_DIR = Path(__file__).resolve().parent / "migrations"

# Any constant will do: it serialises concurrent migrations of one PostgreSQL database.
_PG_MIGRATION_LOCK = 0x68697463


def make_engine(url: str) -> Engine:
    """An engine for ``url`` with the settings the service relies on."""
    parsed = make_url(url)
    if parsed.get_backend_name() == "sqlite":
        if parsed.database and parsed.database != ":memory:":
            Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
        engine = create_engine(url, connect_args={"timeout": 30, "check_same_thread": False})

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection, _record):  # pragma: no cover - exercised via engine
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.execute("PRAGMA busy_timeout=30000")
            cursor.close()

        return engine
    return create_engine(url, pool_pre_ping=True)


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)


def alembic_config() -> Config:
    """The Alembic configuration, in code (no alembic.ini needed in an installed package)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    return cfg


def upgrade_database(engine: Engine, revision: str = "head") -> None:
    """Create or upgrade the schema to ``revision``."""
    cfg = alembic_config()
    with engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": _PG_MIGRATION_LOCK})
        cfg.attributes["connection"] = connection
        command.upgrade(cfg, revision)


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def redacted_url(url: str) -> str:
    """``url`` without its password, for logs and /health."""
    return make_url(url).render_as_string(hide_password=True)


class DatabaseUnreachable(Exception):
    """The database cannot be reached at start-up: ``str(exc)`` names where (never the password),
    :attr:`hint` what to check."""

    def __init__(self, message: str, hint: str):
        super().__init__(message)
        self.hint = hint


def _reason(exc: BaseException, password: str | None) -> str:
    """The driver's own reason, one line: its message's last clause, without the password."""
    orig = getattr(exc, "orig", None) or exc
    if isinstance(orig, OSError) and orig.strerror:
        return f"{orig.strerror} ({orig.filename})" if orig.filename else orig.strerror
    first = next((line.strip() for line in str(orig).splitlines() if line.strip()),
                 type(orig).__name__)
    reason = first.rsplit(": ", 1)[-1].strip() or first
    return reason.replace(password, "***") if password else reason


def check_reachable(url: str, *, timeout_s: float = 10.0) -> None:
    """Connect to ``url`` once and run ``SELECT 1``.

    Parameters
    ----------
    url
        SQLAlchemy URL of the service's database.
    timeout_s
        How long a PostgreSQL server that does not answer is waited for.

    Raises
    ------
    DatabaseUnreachable
        Naming the host and port (or the SQLite file) and the driver's reason, with a hint.
    """
    parsed = make_url(url)
    sqlite = parsed.get_backend_name() == "sqlite"
    try:
        if sqlite:
            engine = make_engine(url)
        else:
            engine = create_engine(url, connect_args={"connect_timeout": max(1, int(timeout_s))})
        try:
            with engine.connect() as connection:
                connection.execute(text("SELECT 1"))
        finally:
            engine.dispose()
    except (SQLAlchemyError, OSError) as exc:
        reason = _reason(exc, parsed.password)
        if sqlite:
            raise DatabaseUnreachable(
                f"cannot open the SQLite database {parsed.database}: {reason}",
                "check that its directory exists and is writable by this user, or set "
                "HITCHFIT_DATA_DIR / HITCHFIT_DATABASE_URL") from None
        host = parsed.host or "localhost"
        port = parsed.port or 5432
        raise DatabaseUnreachable(
            f"cannot reach the database {parsed.database or ''} at {host}:{port} (user "
            f"{parsed.username or '-'}): {reason}",
            f"check that the database server runs and accepts connections on {host}:{port} "
            "from here, and the host, port, user, password and database name in "
            "HITCHFIT_DATABASE_URL") from None
