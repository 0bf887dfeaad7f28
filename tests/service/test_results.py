import asyncio
import json
import sqlite3

import pytest

from fzascan.service.results import Broadcaster, Journal, JournalError, RepeatTracker, payload_hash


def test_journal_ids_are_monotonic_and_survive_reopening(tmp_path):
    path = tmp_path / "j.sqlite3"
    j = Journal(path)
    ids = [j.append({"n": i})["id"] for i in range(5)]
    assert ids == [1, 2, 3, 4, 5]
    j.close()
    j = Journal(path)
    assert [r["n"] for r in j.after(2)] == [2, 3, 4] and j.latest()["id"] == 5
    assert j.append({"n": 5})["id"] == 6 and j.get(3)["n"] == 2 and j.get(99) is None
    assert sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_unwritable_journal_is_a_clear_error(tmp_path):
    (tmp_path / "dir.sqlite3").mkdir()
    with pytest.raises(JournalError, match="cannot open the journal"):
        Journal(tmp_path / "dir.sqlite3")


def test_repeats_within_the_window():
    r = RepeatTracker(window_s=10)
    assert r.check("PAY", 0.0) is True
    assert r.check("PAY", 5.0) is False
    assert r.check("PAY", 16.0) is True  # more than 10 s after the last sighting
    assert r.check("OTHER", 16.0) is True
    assert payload_hash("PAY") != payload_hash("OTHER") and "PAY" not in json.dumps(r._seen)


def test_a_client_that_does_not_read_overflows_alone():
    async def scenario():
        b = Broadcaster(asyncio.get_running_loop(), queue_size=3)
        slow, fast = b.subscribe(), b.subscribe()
        got = []
        for i in range(5):
            b._deliver({"id": i})
            got += await fast.next_batch()
        assert [r["id"] for r in got] == [0, 1, 2, 3, 4]
        assert slow.overflowed and b.overflows == 1
        assert await slow.next_batch() == []  # tells its sender to close it
        b.publish({"id": 5})  # thread-safe path
        await asyncio.sleep(0.01)
        assert [r["id"] for r in await fast.next_batch()] == [5]

    asyncio.run(scenario())
