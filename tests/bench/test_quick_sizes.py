"""The quick sizes of ``fzascan bench --quick``: smaller than the full runs where the figures
allow, with every scripted event, version and row the full run has."""

from __future__ import annotations

import dataclasses

from fzascan.bench import live, realistic
from fzascan.bench.registry import protocols


def test_the_quick_live_script_keeps_every_event_at_the_same_speed():
    full, quick = live.SCRIPT, live.QUICK_SCRIPT
    # blank, A entering, A moving in depth, A leaving (blank), B, B replaced by C: the same
    # events in the same order, codes at the same distances and versions
    assert [(s.code, s.z_start_mm, s.z_end_mm, s.version) for s in quick] == [
        (s.code, s.z_start_mm, s.z_end_mm, s.version) for s in full
    ]
    assert all(q.duration_s <= f.duration_s for q, f in zip(quick, full, strict=True))
    assert sum(s.duration_s for s in quick) < sum(s.duration_s for s in full)
    for q, f in zip(quick, full, strict=True):
        if f.moving:  # the same speed in depth, not a faster move
            assert q.z_end_mm is not None and f.z_end_mm is not None
            assert (q.z_end_mm - q.z_start_mm) / q.duration_s == (f.z_end_mm - f.z_start_mm) / f.duration_s
    assert quick[0].code is None and quick[0].duration_s == full[0].duration_s  # the lead-in stays
    # every recording of a quick run follows it, and its cache key differs from the full one's
    for name, spec in live.specs(True).items():
        assert spec.segments == quick and spec.key(1) != live.SPECS[name].key(1)
        assert dataclasses.replace(spec, segments=full) == live.SPECS[name]
        assert live.spec_of(name, True) == spec and live.spec_of(name, False) == live.SPECS[name]
    assert live.specs(False) == live.SPECS
    segments = [dataclasses.asdict(s) for s in quick]
    assert live.script_text(segments) == (
        "blank 1 s, A 200 mm 1 s, A 200 -> 300 mm 1.5 s, blank 0.5 s, B 320 mm 1 s, C 160 mm 1 s"
    )


def test_the_quick_live_run_replays_the_dfm_at_60_fps_only():
    # the 8-bit 60 fps DFM in place of the 30 fps one, which stays in the full run
    assert list(live.specs(True)) == ["paper-sim", "dfm-60"]
    assert list(live.specs(False)) == ["paper-sim", "dfm", "dfm-60"]
    dfm, dfm60 = live.SPECS["dfm"], live.SPECS["dfm-60"]
    assert (dfm.fps, dfm.bits, dfm60.fps, dfm60.bits) == (30.0, 12, 60.0, 8)
    # the same scenes: the camera, the symbols, the frame files, the moving code's step in time
    assert (dfm60.camera, dfm60.side_mm, dfm60.file_suffix) == (dfm.camera, dfm.side_mm, dfm.file_suffix)
    assert dfm60.move_step_frames / dfm60.fps == dfm.move_step_frames / dfm.fps
    assert live.PROTOCOLS[0].summary.endswith(live.runs_text())
    assert live.runs_text() == (
        "quick: paper-sim (30 fps, 12-bit) and dfm-60 (60 fps, 8-bit) once each, on the quick script; "
        "full: paper-sim with 3 seeds, dfm (30 fps, 12-bit) and dfm-60"
    )


def test_the_quick_live_size_counts_its_frames():
    p = protocols()["live"]
    quick_frames = sum(len(live.plan(s)) for s in live.specs(True).values())
    assert quick_frames == 180 + 360  # paper-sim at 30 fps, the DFM at 60
    assert p.quick.frames == quick_frames + p.quick.cold_frames
    # paper-sim three times, the DFM at 30 and at 60 fps once each, 20 cold frames
    assert p.full.frames == 3 * 225 + 225 + 450 + 20
    assert p.quick.cold_frames >= len(realistic.VERSIONS)  # the cold scans see every version


def test_quick_realistic_calibrates_the_dfm_on_one_frame_per_distance():
    p = protocols()["realistic"]
    assert p.quick.calibration_versions("dfm37ux178") == 1
    assert p.quick.calibration_versions("paper-sim") == 2
    assert {p.full.calibration_versions(s) for s in realistic.SETUPS} == {6}
    # three paper-sim conditions of 6 held-out and 6 calibration frames, the DFM's 6 and 3
    assert p.quick.frames == 3 * (6 + 6) + (6 + 3)
    assert p.full.frames == 3 * (6 * 21 + 18) + (6 * 9 + 18)
    frames, distances = realistic.calibration_frames(
        "gaussian-25dB", seed=1, setup=realistic.SETUPS["paper-sim"], versions_per_distance=1
    )
    assert distances == list(realistic.CALIBRATION_DISTANCES_MM) and len(frames) == 3
