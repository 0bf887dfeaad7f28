"""bench.batch's worker counts and its scaling summary."""

from __future__ import annotations

import pytest

from fzascan.bench import batch


def test_worker_counts_name_each_count_once_in_order():
    assert batch.worker_counts("1,2,all", cores=2) == [1, 2]
    assert batch.worker_counts("all,1,4", cores=8) == [1, 4, 8]
    with pytest.raises(ValueError, match="at least 1"):
        batch.worker_counts("0,2", cores=2)


def test_the_summary_scales_each_count_by_one_workers_throughput():
    runs = [
        {"workers": 1, "batch_fps": 4.0, "speedup": 0.5},
        {"workers": 1, "batch_fps": 6.0, "speedup": 0.7},
        {"workers": 2, "batch_fps": 9.0, "speedup": 1.2},
    ]
    rows = {r["workers"]: r for r in batch.summarise(runs)}
    assert rows[1]["batch_fps"] == 5.0 and rows[1]["per_worker_vs_one"] == 1.0
    assert rows[2]["per_worker_vs_one"] == pytest.approx(9.0 / (2 * 5.0))
    assert batch.summarise([{"workers": 2, "batch_fps": 9.0, "speedup": 1.2}])[0]["per_worker_vs_one"] is None
