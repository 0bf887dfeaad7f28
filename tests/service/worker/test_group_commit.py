"""Group commit: the results of one publisher wake-up share one fsync'd transaction, and none
is broadcast before its commit (the outbox rule), against a real SQLite journal whose commit
is held the way a slow SD card holds it."""

from __future__ import annotations

import sqlite3
import threading

import pytest

from fzascan.service.results import Journal
from fzascan.service.worker import Worker, WorkerOptions

from .conftest import CAM, OPTIONS, ListDriver, frame, wait_for


class HeldJournal(Journal):
    """A journal whose commit, while :attr:`hold` is clear, waits for it: a disk whose fsync
    takes as long as the test says."""

    def __init__(self, path) -> None:
        super().__init__(path)
        self.hold = threading.Event()
        self.in_commit = threading.Event()

    def _commit(self) -> None:
        self.in_commit.set()
        self.hold.wait(120.0)
        super()._commit()


def committed_id(path) -> int:
    """The highest id another connection sees: only what is committed."""
    db = sqlite3.connect(path)
    try:
        return int(db.execute("SELECT coalesce(max(id), 0) FROM results").fetchone()[0])
    finally:
        db.close()


def test_a_burst_shares_commits_and_nothing_is_broadcast_before_its_commit(tmp_path):
    n = 6
    path = tmp_path / "j.sqlite3"
    journal = HeldJournal(path)
    published: list[dict] = []
    seen_committed: list[int] = []

    def publish(record: dict) -> None:
        seen_committed.append(committed_id(path))  # on the publisher thread, as it broadcasts
        published.append(record)

    driver = ListDriver([frame(i) for i in range(n)], end=False)
    worker = Worker(
        driver=driver,
        camera=CAM,
        scan_options=OPTIONS,
        journal=journal,
        publish=publish,
        worker_options=WorkerOptions(warm_up=False, scan_workers=2, lossless=True),
    )
    worker.start()
    try:
        # the first wake-up's commit is held; every later frame is scanned meanwhile and
        # waits in the outbox (every ticket issued and released)
        box = worker.outbox
        wait_for(journal.in_commit.is_set)
        wait_for(lambda: box._issued == n and box.outstanding() == len(box._done))
        assert published == [] and committed_id(path) == 0  # nothing seen before its commit
        journal.hold.set()
        wait_for(lambda: len(published) == n)
    finally:
        journal.hold.set()
        worker.stop()
    ids = [r["id"] for r in published]
    assert ids == list(range(1, n + 1))
    assert [r["frame"]["sequence"] for r in published] == list(range(n))
    # the held group, then the burst behind it in one transaction: not one commit per result
    assert 1 <= journal.commits <= 2
    assert all(seen >= r["id"] for seen, r in zip(seen_committed, published, strict=True))
    assert worker.state.last_result_id == n
    journal.close()


def test_a_group_is_committed_all_or_none(tmp_path):
    journal = Journal(tmp_path / "j.sqlite3")
    stored = journal.append_many([{"n": 0}, {"n": 1}])
    assert [r["id"] for r in stored] == [1, 2] and journal.commits == 1
    with pytest.raises(TypeError):
        journal.append_many([{"n": 2}, {"bad": object()}])  # not JSON: the whole group rolls back
    assert journal.last_id() == 2 and journal.commits == 1
    assert [r["id"] for r in journal.append_many([{"n": 2}])] == [3]
    journal.close()


class FullDiskJournal(Journal):
    """A journal whose every commit fails the way a full disk's does."""

    def _commit(self) -> None:
        raise sqlite3.OperationalError("database or disk is full")


def test_a_refused_commit_still_broadcasts_each_record_without_an_id(tmp_path):
    published: list[dict] = []
    worker = Worker(
        driver=ListDriver([]),
        camera=CAM,
        scan_options=OPTIONS,
        journal=FullDiskJournal(tmp_path / "j.sqlite3"),
        publish=published.append,
        worker_options=WorkerOptions(warm_up=False),
    )
    records = [worker.process(frame(i)) for i in range(2)]
    assert [r["id"] for r in records if r is not None] == [None, None] and published == records
    assert worker.state.journal_errors == 2 and "disk is full" in (worker.state.last_error or "")
    assert worker.state.last_result_id == 0 and worker.journal.last_id() == 0
