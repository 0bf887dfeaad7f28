import json

from fzascan.bench import coldscan
from fzascan.bench.harness import ROOT


def test_the_cold_scan_bench_scans_each_frame_both_ways_and_compares_the_answers(tmp_path):
    assert coldscan.main(["--frames", "1", "--rounds", "1", "--out", str(tmp_path)]) == 0
    result = json.loads((tmp_path / "coldscan.json").read_text())
    rows = {(r["scan"], r["cores"]): r for r in result["rows"]}
    assert set(rows) == {(v, c) for v in coldscan.VARIANTS for c in coldscan.CORES}
    for row in rows.values():
        assert row["decoded"] == 1 and row["same_answer_as_one_core"]
        assert row["median_ms"]["total"] >= row["median_ms"]["focus"] > 0
    assert "refine" in rows[("full", "two cores")]["median_ms"]
    assert "refine" not in rows[("no fit, no cross-check", "one core")]["median_ms"]


def test_the_command_row_runs_fzascan_scan_and_reads_its_own_peak_memory():
    """The command is the real console entry in a child interpreter; its peak memory is the
    child's own high-water mark, not the parent's pages a fork shared before the exec; each
    file's line is timed as it arrives, in the order of the files."""
    sample = ROOT / "service" / "samples" / "paper-sim-qr.png"
    wall_s, arrivals, peak_mb, lines = coldscan._command([sample, sample], "paper-sim")
    assert [line["file"] for line in lines] == [str(sample)] * 2
    assert [c["text"] for c in lines[0]["codes"]] == ["fzascan sample v3-M 230mm"]
    assert len(arrivals) == 2 and 0 < arrivals[0] <= arrivals[1] <= wall_s
    assert peak_mb > 0
