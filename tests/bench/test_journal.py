"""The slow-disk protocol: its journal holds each commit for the delay and still commits
every record; one short stream through a real worker publishes decoded results that share
commits, and the report shows every delay."""

from __future__ import annotations

from fzascan.bench import journal
from fzascan.bench.registry import protocols


def test_a_slow_journal_commits_each_group_once_and_loses_nothing(tmp_path):
    slow = journal.SlowJournal(tmp_path / "j.sqlite3", 0.03)
    stored = slow.append_many([{"codes": [], "n": i} for i in range(3)])
    stored += slow.append_many([{"codes": [], "n": 3}])
    assert [r["id"] for r in stored] == [1, 2, 3, 4]
    assert slow.commits == 2 and slow.last_id() == 4
    slow.close()


def test_one_short_stream_shares_commits_and_reads_the_recording():
    row = journal.stream(30.0, 2.0)
    assert row["results"] > 0 and row["decoded_pct"] == 100.0
    assert row["results_per_commit"] is not None and row["results_per_commit"] >= 1.0
    assert row["frames_captured"] >= row["results"]
    lines = journal.report({"fps": journal.FPS, "rows": [{**row, "rate_vs_no_delay": None}]})
    assert lines[0].startswith("## ") and any(line.startswith("| 30 |") for line in lines)


def test_the_quick_size_keeps_a_delay_free_reference_and_the_kiosk_delay():
    p = protocols()["journal"]
    assert 0.0 in p.quick.delays_ms and 30.0 in p.quick.delays_ms
    assert set(p.quick.delays_ms) <= set(p.full.delays_ms) and p.full.window_s >= p.quick.window_s
