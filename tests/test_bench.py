"""The benchmark suite runs and reports (its figures are not asserted: it is no timed test)."""

import json

from bench.suite import _pareto, report
from service.cli import main


def test_pareto_front():
    pts = [("a", 10.0, 90.0), ("b", 20.0, 95.0), ("c", 30.0, 94.0), ("d", 5.0, 50.0)]
    assert sorted(_pareto(pts, better_high=True)) == ["a", "b", "d"]
    assert sorted(_pareto([("x", 1.0, 2.0), ("y", 2.0, 1.0), ("z", 3.0, 3.0)], better_high=False)) == [
        "x",
        "y",
    ]


def test_fzascan_bench_stages_writes_results_and_report(tmp_path, capsys):
    assert main(["bench", "--quick", "--protocol", "stages", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    stages = results["stages"]
    assert stages["one_real_fft_ms"] > 0 and stages["admm_iteration_ms"] > stages["one_real_fft_ms"]
    assert set(stages["scan_stages_ms"]) >= {"focus", "admm", "decode", "total"}
    text = (tmp_path / "report.md").read_text()
    assert "## Stages against their FFT floor" in text and "one ADMM iteration" in text
    assert report(results) == text
    assert "Stages against" in capsys.readouterr().out
