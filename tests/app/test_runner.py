"""app.runner against the executor interface: a second executor is one small class.

The executor here runs each unit in a thread of this process (the real worker function, the
real database and blob store), which is all the runner needs to dispatch, collect and report.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import Future, ThreadPoolExecutor

from service_helpers import upload

from app import fit_store
from app.executors import ExecutorUnavailable, WorkUnit
from app.runner import JobRunner
from app.worker import WorkerConfig, execute_fit

QUICK = {"model": "velocity", "compare": [], "cross_validate": False,
         "pso": {"particles": 8, "iterations": 10, "restarts": 1, "seed": 2}}


class ThreadExecutor:
    """Units in threads of this process; ``refuse`` makes the next submissions fail."""

    def __init__(self, config: WorkerConfig):
        self.config = config
        self.capacity = 1
        self.refuse = 0
        self.units: list[WorkUnit] = []
        self._pool: ThreadPoolExecutor | None = None

    def start(self) -> None:
        self._pool = ThreadPoolExecutor(1)

    def submit(self, unit: WorkUnit) -> Future[str]:
        if self.refuse:
            self.refuse -= 1
            raise ExecutorUnavailable("no threads today")
        self.units.append(unit)
        return self._pool.submit(execute_fit, unit.fit_id, unit.attempt, self.config)

    def broken(self, exc: BaseException) -> bool:
        return False

    def restart(self) -> None:
        pass

    def shutdown(self, *, terminate: bool) -> None:
        self._pool.shutdown(wait=True)

    def where(self) -> str:
        return "threads"


def _wait(factory, fit_id: str, timeout_s: float = 120.0) -> str:
    deadline = time.monotonic() + timeout_s
    while True:
        with factory() as session:
            status = fit_store.get(session, fit_id).status
        if status not in ("queued", "running") or time.monotonic() > deadline:
            return status
        time.sleep(0.05)


def test_a_runner_on_another_executor_runs_queued_fits(make_client, run_files, data_dir):
    client = make_client()
    ids = [upload(client, run_files(f"BR10{s:03d}", 10000, s)).json()["id"] for s in (60, 80)]
    services = client.app.state.services
    config = WorkerConfig(database_url=services.settings.resolved_database_url,
                          data_dir=str(data_dir), progress_interval_s=0.0)
    # The app's own runner must not take the fits: stop it, and queue through the store.
    client.portal.call(services.runner.stop)
    fit = client.post("/fits", json={"run_ids": ids, **QUICK}).json()
    refused = client.post("/fits", json={"run_ids": ids, **QUICK, "single_group": True}).json()

    executor = ThreadExecutor(config)
    executor.refuse = 1  # the first submission fails: the fit goes back to the queue, retried
    runner = JobRunner(services.factory, executor, poll_interval_s=0.05)

    async def run() -> tuple[str, str, dict]:
        await runner.start()
        try:
            first = await asyncio.to_thread(_wait, services.factory, fit["id"])
            second = await asyncio.to_thread(_wait, services.factory, refused["id"])
            return first, second, runner.status()
        finally:
            await runner.stop()

    first, second, status = asyncio.run(run())
    assert (first, second) == ("succeeded", "succeeded")
    assert [u.fit_id for u in executor.units] == [fit["id"], refused["id"]]
    assert all(u.load_case is None for u in executor.units)
    # The refused submission gave its claim back: the fit ran under its second claim.
    assert [u.attempt for u in executor.units] == [2, 1]
    assert status == {"ok": True, "configured": 1, "running": 0, "queued": 0, "pool": "ok"}
    body = client.get(f"/fits/{fit['id']}").json()
    assert body["request"]["run_ids"] == ids  # the client's request, echoed as sent
    assert body["report"]["settings"]["particles"] == 8  # the stored options, fitted
