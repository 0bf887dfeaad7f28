"""The light protocol: its plan holds the rows it reports, and one banded frame is scored."""

from __future__ import annotations

import dataclasses

from fzascan.bench import light
from fzascan.bench.registry import protocols


def test_the_plan_shows_the_same_codes_in_every_row_and_counts_its_frames():
    size = light.LightSize((0.1, 0.3), (60, 400), 3, (1000,), 2)
    frames = light.plan(size, seed=5)
    assert len(frames) == size.frames == 5 * 3 + 2
    rows: dict[str, list[light.FlickerFrame]] = {}
    for f in frames:
        rows.setdefault(f.row, []).append(f)
    assert list(rows) == [
        "none",
        "depth 10%, period 60 rows",
        "depth 10%, period 400 rows",
        "depth 30%, period 60 rows",
        "depth 30%, period 400 rows",
        "dfm: depth 20%, period 1000 rows",
    ]
    codes = [[(f.payload, f.distance_mm, f.seed) for f in rows[name]] for name in list(rows)[:5]]
    assert all(c == codes[0] for c in codes)  # the rows differ by the lamp alone
    assert {f.version for f in frames if f.camera == "paper-sim"} == {1, 2, 3}
    assert light.plan(size, seed=5) == frames and light.plan(size, seed=6) != frames


def test_a_banded_frame_is_read_and_its_lamp_measured():
    size = light.LightSize((0.3,), (60,), 1, (), 0)
    frame = light.plan(size, seed=3)[1]
    assert frame.depth == 0.3 and frame.period_rows == 60
    row = light.flicker_frame(frame)
    clean = light.flicker_frame(dataclasses.replace(frame, depth=0.0))
    assert clean["ok"] and clean["found_depth"] is None
    # the bands cost the frame nothing: read, and at the distance the same frame gives without
    assert row["ok"] and abs(row["error"] - clean["error"]) < 0.005
    assert abs(row["found_depth"] / 0.3 - 1) < 0.03 and abs(row["found_period_rows"] / 60 - 1) < 0.01


def test_the_report_has_a_line_per_row():
    rows = [
        {"row": "none", "ok": True, "error": 0.002, "depth": 0.0, "period_rows": 0.0, "found_depth": None}
        | {"found_period_rows": None, "scan_ms": 90.0},
        {"row": "depth 10%, period 60 rows", "ok": False, "error": 0.02, "depth": 0.1, "period_rows": 60.0}
        | {"found_depth": 0.101, "found_period_rows": 60.3, "scan_ms": 95.0},
    ]
    section = {
        "second_harmonic": 0.3,
        "targets": light.TARGETS,
        "rows": {r["row"]: light.summarise([r]) for r in rows},
    }
    lines = light.report_light(section)
    assert lines[0].startswith("## Light")
    assert "| none | 1 | 100 | 0.20 / 0.20 | 0 | - | 90 |" in lines
    assert "| depth 10%, period 60 rows | 1 | 0 | 2.00 / 2.00 | 1 | 1.0 / 0.50 | 95 |" in lines


def test_the_protocol_is_registered_with_a_smaller_quick_size():
    p = protocols()["light"]
    assert p.quick.frames < p.full.frames
    assert set(p.quick.depths) <= set(p.full.depths) and set(p.quick.periods_rows) <= set(p.full.periods_rows)
