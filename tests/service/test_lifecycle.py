"""Startup and shutdown through the lifespan's exit stack: whatever was opened before a
failure is closed again (the driver, the journal, the worker's threads), whichever step
fails, and a driver that fails after startup (its start, its first read) still has every
resource closed at shutdown."""

from __future__ import annotations

import sqlite3
import threading
import warnings

import pytest

from fzascan.drivers.base import BaseDriver, DriverError, Frame
from fzascan.service import app as app_module
from fzascan.service.app import create_app
from fzascan.service.results import Journal
from fzascan.service.worker import Worker
from tests.service.conftest import settings_for, wait_for

with warnings.catch_warnings():
    warnings.filterwarnings("ignore", "Using `httpx` with `starlette.testclient`")
    from fastapi.testclient import TestClient


class FailingDriver(BaseDriver):
    """A driver that fails at ``fail`` (``open``, ``start``, ``read`` or nowhere) and counts
    its closes."""

    def __init__(self, fail: str | None) -> None:
        super().__init__("failing")
        self.fail = fail
        self.closes = 0
        self.read_tried = threading.Event()
        self.start_tried = threading.Event()

    def supported_controls(self) -> frozenset[str]:
        return frozenset()

    def close(self) -> None:
        self.closes += 1
        super().close()

    def _open(self) -> None:
        if self.fail == "open":
            raise DriverError("failing: no camera")

    def _close(self) -> None: ...

    def _start(self) -> None:
        self.start_tried.set()
        if self.fail == "start":
            raise DriverError("failing: acquisition refused")

    def _stop(self) -> None: ...

    def _read(self, deadline: float) -> Frame:
        self.read_tried.set()
        raise DriverError("failing: the first read failed")


@pytest.fixture
def opened(monkeypatch):
    """The journals and workers the app makes, recorded as they are made."""
    made: dict[str, list] = {"journals": [], "workers": []}

    class RecordedJournal(Journal):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            made["journals"].append(self)

    class RecordedWorker(Worker):
        def __init__(self, *args, **kw) -> None:
            super().__init__(*args, **kw)
            made["workers"].append(self)

    monkeypatch.setattr(app_module, "Journal", RecordedJournal)
    monkeypatch.setattr(app_module, "Worker", RecordedWorker)
    return made


def settings(tmp_path):
    return settings_for(tmp_path, tmp_path, camera="paper-sim", web=False, allowed_hosts=["testserver"])


def closed(journal: Journal) -> bool:
    try:
        journal._db.execute("SELECT 1")
    except sqlite3.ProgrammingError:
        return True
    return False


def assert_all_closed(driver: FailingDriver, opened: dict) -> None:
    assert driver.closes == 1 and not driver.is_open and not driver.running
    assert len(opened["journals"]) == 1 and closed(opened["journals"][0])
    for worker in opened["workers"]:
        assert worker.state.state == "stopped" and not worker.tuning.applied
        # stopped: a thread still in its warm-up (compiled, not interruptible) ends after it
        assert worker.threads()
        wait_for(lambda w=worker: not any(w.threads_alive().values()), timeout=120)


def test_a_driver_that_cannot_open_leaves_nothing_open(tmp_path, opened):
    driver = FailingDriver("open")
    with pytest.raises(DriverError, match="no camera"):
        with TestClient(create_app(settings(tmp_path), driver=driver)):
            pass
    assert opened["workers"] == []  # never made: the failure came first
    assert_all_closed(driver, opened)


@pytest.mark.parametrize("step", ["retention", "uploads"])
def test_a_failure_after_the_worker_started_stops_it_and_closes_the_rest(tmp_path, opened, monkeypatch, step):
    def refuse(*args, **kw):
        raise RuntimeError(f"{step} refused")

    if step == "retention":
        monkeypatch.setattr(app_module.Retention, "start", refuse)
    else:
        monkeypatch.setattr(app_module, "UploadPool", refuse)
    driver = FailingDriver(None)
    with pytest.raises(RuntimeError, match=f"{step} refused"):
        with TestClient(create_app(settings(tmp_path), driver=driver)):
            pass
    if step == "retention":  # failed before the worker was started: it was never started
        assert [w.threads() for w in opened["workers"]] == [[]]
        opened["workers"] = []
    assert_all_closed(driver, opened)


@pytest.mark.parametrize("fail", ["start", "read"])
def test_a_driver_failing_after_startup_is_served_degraded_and_closed_at_shutdown(tmp_path, opened, fail):
    driver = FailingDriver(fail)
    with TestClient(create_app(settings(tmp_path), driver=driver)) as client:
        wait_for((driver.start_tried if fail == "start" else driver.read_tried).is_set, timeout=120)
        wait_for(lambda: client.get("/health").json()["worker"]["last_error"], timeout=60)
        assert client.get("/health").json()["status"] != "ok"
    assert_all_closed(driver, opened)
