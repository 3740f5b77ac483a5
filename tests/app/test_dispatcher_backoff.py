"""The runner when the database fails: a growing pause, one log line when it starts failing and
one when it works again (not one per retry), and work resumes by itself."""

from __future__ import annotations

import asyncio
import logging
import time
from concurrent.futures import Future

from app.db import make_engine, make_sessionmaker, upgrade_database
from app.runner import JobRunner


class IdleExecutor:
    """Takes no work: the database is what this test is about."""

    capacity = 1

    def start(self) -> None:
        pass

    def submit(self, unit) -> Future[str]:
        raise AssertionError("nothing is queued")

    def broken(self, exc: BaseException) -> bool:
        return False

    def restart(self) -> None:
        pass

    def shutdown(self, *, terminate: bool) -> None:
        pass

    def where(self) -> str:
        return "nowhere"


def test_database_errors_back_off_and_log_once_per_state_change(tmp_path, caplog):
    # Nothing listens on port 1: every connection is refused at once.
    dead = make_engine("postgresql+psycopg://postgres@127.0.0.1:1/none?connect_timeout=1")
    good = make_engine(f"sqlite:///{tmp_path / 'db' / 'hitchfit.db'}")
    upgrade_database(good)
    runner = JobRunner(make_sessionmaker(dead), IdleExecutor(), poll_interval_s=0.02,
                       heartbeat_s=0.02, lease_s=1.0)

    def lines(word: str) -> list[str]:
        return [r.getMessage() for r in caplog.records
                if r.name == "hitchfit.jobs" and word in r.getMessage()]

    async def scenario() -> tuple[list[str], int, list[str]]:
        await runner.start()
        try:
            deadline = time.monotonic() + 30
            while (runner._dispatch_backoff.failures < 5
                   or runner._heartbeat_backoff.failures < 5) and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            failing = lines("failed")
            retries = runner._dispatch_backoff.failures
            runner.factory = make_sessionmaker(good)  # the database is back
            deadline = time.monotonic() + 30
            while len(lines("works again after")) < 2 and time.monotonic() < deadline:
                await asyncio.sleep(0.05)
            return failing, retries, lines("works again after")
        finally:
            await runner.stop()

    with caplog.at_level(logging.WARNING, logger="hitchfit.jobs"):
        try:
            failing, retries, recovered = asyncio.run(scenario())
        finally:
            dead.dispose()
            good.dispose()
    assert retries >= 5
    # Five or more failed attempts of each loop, one line each when they started failing ...
    assert len(failing) == 2, failing
    assert any("job dispatch" in m for m in failing) and any("heartbeat" in m for m in failing)
    assert all("OperationalError" in m and "retrying" in m for m in failing)
    # ... and one each when they worked again.
    assert len(recovered) == 2, recovered
    assert runner._dispatch_backoff.failures == runner._heartbeat_backoff.failures == 0
