"""Fixtures of the service tests: databases (SQLite and a real PostgreSQL), app clients, runs.

PostgreSQL: ``HITCHFIT_TEST_POSTGRES_URL`` (default ``postgresql+psycopg://postgres@127.0.0.1:5432/
test``). Each test gets a schema of its own (``search_path`` in the URL), dropped afterwards, so
tests never see each other's rows. Unreachable server: the PostgreSQL variants skip, unless
``HITCHFIT_REQUIRE_POSTGRES=1`` (CI), where they fail.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from service_helpers import postgres_schema_url, run_files_in

from app.db import make_engine, make_sessionmaker, upgrade_database
from app.main import create_app
from app.settings import Settings
from app.tables import RunRow, utcnow


@pytest.fixture(params=["sqlite", pytest.param("postgres", marks=pytest.mark.postgres)])
def database_url(request, tmp_path: Path) -> Iterator[str]:
    """The database of one test: a SQLite file, or a fresh schema of the PostgreSQL server."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'db' / 'hitchfit.db'}"
    else:
        yield from postgres_schema_url()


@pytest.fixture
def factory(database_url: str):
    """A session factory on a migrated database holding one run, ``r1`` (the fit store's tests)."""
    engine = make_engine(database_url)
    upgrade_database(engine)
    made = make_sessionmaker(engine)
    with made() as session:
        session.add(RunRow(id="r1", upload_key="k1", sha256="0" * 64, name="BR10060",
                           format="csv-native", payload_kg=10000.0, speed_kmh=60.0, n_samples=10,
                           build_options={}, channels_used={}, summary={}, warnings=[],
                           created_at=utcnow()))
        session.commit()
    yield made
    engine.dispose()


@pytest.fixture
def data_dir(tmp_path: Path) -> Path:
    return tmp_path / "data"


@pytest.fixture
def make_client(database_url: str, data_dir: Path):
    """``make_client(**settings)`` -> a TestClient whose lifespan runs (closed at teardown)."""
    opened: list[TestClient] = []

    def make(**overrides) -> TestClient:
        values = dict(data_dir=data_dir, database_url=database_url, workers=1,
                      progress_interval_s=0.05, warm_workers=False)
        values.update(overrides)
        client = TestClient(create_app(Settings(**values)))
        client.__enter__()
        opened.append(client)
        return client

    def close(client: TestClient) -> None:
        """Stop ``client``'s app (its lifespan shutdown runs) before the test ends."""
        opened.remove(client)
        client.__exit__(None, None, None)

    make.close = close
    yield make
    for client in reversed(opened):
        client.__exit__(None, None, None)


@pytest.fixture
def client(make_client) -> TestClient:
    return make_client()


@pytest.fixture
def run_files(tmp_path: Path):
    """``run_files(name, payload_kg, speed_kmh, fmt)`` -> list of (filename, bytes)."""
    return run_files_in(tmp_path / "runs")
