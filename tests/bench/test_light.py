"""The light protocols: the flicker plan holds the rows it reports, and one banded frame is
scored; the light steps' segment figures from a synthetic stream, their report and timeline,
and one short stream through the real service."""

from __future__ import annotations

import dataclasses

import pytest

from fzascan.bench import light
from fzascan.bench.live import Capture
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


# -- light steps -------------------------------------------------------------------------------

SCHEDULE = [(0.0, 1.0), (1.0, 20.0)]


def synthetic_stream() -> tuple[list[dict], list[dict]]:
    """Results and metered frames of two 1 s segments, on the stream's clock (seconds)."""

    def result(t, captured, recv, decoded, exposure):
        return {"t_s": t, "captured_at_s": captured, "recv_s": recv, "decoded": decoded} | {
            "exposure_us": exposure,
            "gain_db": 0.0,
        }

    results = [
        result(0.0, 0.0, 0.3, True, 1500.0),
        result(0.4, 0.42, 0.6, True, 1500.0),
        result(0.8, 0.85, 1.0, False, 1500.0),
        result(1.0, 1.1, 1.4, False, 1500.0),  # the step's frame, still at the old exposure
        result(1.3, 1.35, 1.7, True, 80.0),
        result(1.6, 1.62, 1.9, True, 75.0),
        result(1.9, 1.95, 2.2, True, 80.0),
    ]

    def frame(t, level, clipped, last_read):
        return {"t_s": t, "level": level, "clipped_fraction": clipped, "last_read_s": last_read}

    metered = [
        frame(0.0, 0.8, 0.0, 0.05),
        frame(0.5, 0.8, 0.0, 0.55),
        frame(0.7, 0.8, 0.001, 0.75),
        frame(0.9, 0.8, 0.0, 1.05),  # the last /health read before the step's frame was metered
        frame(1.0, 1.0, 0.5, 1.12),
        frame(1.1, 0.05, 0.0, 1.2),
        frame(1.2, 0.8, 0.0, 1.3),
        frame(1.5, 0.8, 0.0, 1.6),
        frame(1.8, 0.8, 0.0, 1.9),
    ]
    return results, metered


def test_the_segment_figures_of_a_synthetic_stream():
    results, metered = synthetic_stream()
    first, second = light.segment_figures(
        results, metered, schedule=SCHEDULE, end_s=2.0, settle_s=0.5, tail_s=0.5
    )
    # the stream's start: no step; read 0.3 s after its first frame, which was read
    assert first["step"] is None and first["results"] == 3 and first["decoded"] == 2
    assert first["step_captured_s"] == 0.0 and first["capture_lag_s"] == 0.0
    assert first["read_after_step_s"] == pytest.approx(0.3) and first["first_read_frame_after_step_s"] == 0.0
    assert first["tail_results"] == 1 and first["decoded_tail_pct"] == 0.0  # 0.8 s: not read
    # after 0.5 s: 0.5, 0.7 and 0.9 s metered, 0.7 s clipped
    assert first["metered_frames"] == 3 and first["clipped_frames"] == 1
    assert first["clipped_frames_pct"] == pytest.approx(100 / 3) and first["clipped_fraction_max"] == 0.001
    assert first["settled_after_s"] == 0.0
    assert first["exposure_us_tail"] == 1500.0
    # the step: its frame was captured after the last sign of the frame before it (1.05 s),
    # the first read at the client at 1.7 s, of the frame 0.3 s after the step
    assert second["step"] == 20.0 and second["results"] == 4 and second["decoded"] == 3
    assert second["step_captured_s"] == 1.05 and second["capture_lag_s"] == pytest.approx(0.05)
    assert second["read_after_step_s"] == pytest.approx(0.65)
    assert second["first_read_frame_after_step_s"] == pytest.approx(0.3)
    assert second["tail_results"] == 2 and second["decoded_tail_pct"] == 100.0
    assert (
        second["metered_frames"] == 2 and second["clipped_frames"] == 0 and second["clipped_frames_pct"] == 0
    )
    # clipped at the step, then too dark: in the loop's band from 1.2 s
    assert second["settled_after_s"] == pytest.approx(0.2)
    assert second["exposure_us_tail"] == 77.5 and second["gain_db_tail"] == 0.0
    assert light.meets_targets(first) == {"decoded_tail_pct": False, "clipped_frames_pct": False}
    assert light.meets_targets(second) == {
        "read_after_step_s": False,  # 0.65 s, over 0.5
        "decoded_tail_pct": True,
        "clipped_frames_pct": True,
    }


def test_a_segment_without_results_has_no_figures_but_its_bounds():
    (only,) = light.segment_figures([], [], schedule=[(0.0, 1.0)], end_s=2.5)
    assert only["results"] == 0 and only["step_captured_s"] == 0.0
    for key in ("read_after_step_s", "decoded_tail_pct", "clipped_frames_pct", "settled_after_s"):
        assert only[key] is None
    assert light.meets_targets(only) == {"decoded_tail_pct": False, "clipped_frames_pct": False}


def synthetic_capture(size: light.LightStepSize, seed: int) -> tuple[Capture, list[dict]]:
    """The websocket's records and /health's exposure samples of a stream of ``size`` that read
    every frame 0.1 s after its capture, the camera on its grid from wall time 1000 s."""
    payload = light.step_payload(seed)
    cap = Capture(loadavg_start=(1.0, 1.0, 1.0), loadavg_end=(1.2, 1.0, 1.0), spawned_s=990.0)
    samples = []
    for i in range(size.frames + 1):
        t = i / size.fps
        level = size.levels[min(int(t // size.segment_s), len(size.levels) - 1)]
        exposure = 1500.0 / level
        record = {
            "codes": [{"text": payload}] if i % 3 else [],
            "frame": {"exposure_us": exposure, "gain_db": 0.0, "captured_s": 1000.0 + t},
            "truth": {"stream_time_s": t, "light_level": level},
            "live": {"path": "tracked"},
            "timings_ms": {"total": 40.0},
        }
        cap.messages.append((1000.1 + t, record))
        clipped = 0.2 if i % 10 == 0 else 0.0
        samples.append({"wall_s": 1000.01 + t, "frames": i + 1, "level": 0.8, "clipped_fraction": clipped})
    cap.samples = [(1000.0, 10.0, 20.0), (1000.0 + size.duration_s, 13.0, 23.0)]
    cap.end_reason = "a frame past the schedule's end came back: every step's results are in"
    return cap, samples


def test_the_section_reports_every_segment_and_plots_its_timeline(tmp_path):
    size = light.LightStepSize(1.0, levels=(1.0, 20.0, 0.05), fps=10.0)
    cap, samples = synthetic_capture(size, seed=7)
    section = light.step_section(size, seed=7, cap=cap, samples=samples, service={}, wall_s=5.0)
    assert section["results_in_schedule"] == 30 and section["metered_in_schedule"] == 30
    assert [s["level"] for s in section["segments"]] == [1.0, 20.0, 0.05]
    for s in section["segments"]:
        # frames 1, 2 of each three read; frame 0 of each ten clipped (none after 0.5 s)
        assert s["results"] == 10 and s["decoded"] in (6, 7) and s["clipped_frames"] == 0
        assert s["capture_lag_s"] == pytest.approx(0.0, abs=1e-6)
    # the step's own frame read, 0.1 s after its capture
    assert section["segments"][1]["read_after_step_s"] == pytest.approx(0.1, abs=1e-6)
    assert section["server_cpu_cores"] == pytest.approx(3.0 / size.duration_s)
    assert section["paths"] == {"tracked": 30}
    lines = light.report_light_step(section)
    assert lines[0] == "## Light steps through the running service"
    rows = [line for line in lines if line[:3] in ("| 0", "| 1", "| 2")]
    assert [row.split(" | ")[0] for row in rows] == ["| 0-1 s (start)", "| 1-2 s (x20)", "| 2-3 s (x0.0025)"]
    assert rows[1].split(" | ")[2] == "0.10 (0.00; 0.00)"  # read 0.1 s after the step, of its own frame
    assert "**(missed)**" in rows[0]  # 6 of 10 decoded: under 95 %
    assert light.plot_light_step(section, tmp_path) == ["light_step_timeline.png"]
    png = (tmp_path / "light_step_timeline.png").read_bytes()
    assert png.startswith(b"\x89PNG") and len(png) > 10_000


def test_the_light_step_protocol_runs_in_this_process_with_a_smaller_quick_size():
    p = protocols()["light-step"]
    assert not p.engine and p.plot is light.plot_light_step
    assert p.quick.frames < p.full.frames and p.quick.levels == p.full.levels == light.STEP_LEVELS
    assert p.quick.segment_s >= light.SETTLE_S + light.TAIL_S  # every figure has its frames
    assert [level for _, level in p.quick.schedule()] == [1.0, 20.0, 1.0, 0.05, 1.0]


#: a small sensor, so that the stream's scans are quick whatever else the machine runs
SMALL_CAMERA = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [128, 128]}


def test_a_short_stream_through_the_service_follows_the_step():
    size = light.LightStepSize(
        1.5, levels=(1.0, 20.0), fps=15.0, camera=SMALL_CAMERA, version=1, side_mm=120.0
    )
    section = light.light_step(size, seed=5)
    results, metered = section["results"], section["metered"]
    assert section["results_in_schedule"] >= 2, section["end_reason"]
    assert [r["t_s"] for r in results] == sorted(r["t_s"] for r in results)  # in frame order
    assert all(r["exposure_us"] > 0 and r["light_level"] in (1.0, 20.0) for r in results)
    # the loop metered the stream and, after the x20 step, cut the exposure (by about 20)
    assert len(metered) >= 5 and metered[0]["exposure_us"] > 0
    before = [m["exposure_us"] for m in metered if m["t_s"] < size.segment_s]
    final = section["exposure_final"]
    assert final["mode"] == "auto" and final["requests"] >= 1 and final["frames"] > size.frames
    assert final["exposure_us"] < min(before) / 5
    assert [s["segment"] for s in section["segments"]] == [0, 1]
