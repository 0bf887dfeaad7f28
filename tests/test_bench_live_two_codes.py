"""bench.live's two-code recording: its per-code figures from messages made by hand, and the
recording's truth (the end-to-end replay is the benchmark's own run, not a test)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from fzascan.bench import live
from fzascan.drivers.recording import read_recording


def test_per_code_figures_of_known_messages():
    fps, t0 = 10.0, 1000.0
    both = ["N", "F"]
    truths = [
        {"frame_index": i, "t_s": i / fps, "codes": c, "distances_mm": [180.0, 300.0] if c else []}
        for i, c in enumerate([[], both, both, both, both])
    ]

    def message(index: int, recv_after_s: float, own: tuple[float | None, float | None], frame_mm: float):
        codes = [{"text": t, "distance_mm": d} for t, d in zip(both, own, strict=True)]
        record = {
            "codes": codes,
            "distance_mm": frame_mm,
            "truth": truths[index],
            "live": {"path": "tracked"},
        }
        return t0 + index / fps + recv_after_s, record

    cap = live.Capture()
    cap.messages = [
        message(0, 0.01, (None, None), 250.0),  # blank: not counted
        message(1, 0.05, (None, None), 264.0),  # published at once at the frame's focus
        message(2, 0.30, (181.8, 297.0), 181.8),  # the per-code job landed: 0.5 s after entry
        message(3, 0.25, (181.8, 297.0), 181.8),  # results leave in frame order
        message(4, 0.20, (None, None), 264.0),  # measured afresh: pending again
    ]
    p = live.per_code_figures(cap, truths, t0)
    assert p["results_in_view"] == 4 and p["every_code_decoded_pct"] == 100.0
    assert p["every_code_own_distance_pct"] == 50.0 and abs(p["own_distance_kept_pct"] - 100 * 2 / 3) < 1e-9
    assert abs(p["entry_to_first_result_ms"] - 50.0) < 1e-6
    assert abs(p["entry_to_own_distances_ms"] - 400.0) < 1e-6
    assert np.isclose(p["own_distance_error_pct"]["mean_abs"], 1.0)
    assert np.isclose(p["own_distance_error_pct"]["max_abs"], 1.0)
    # the frame's one distance: the focus between the codes, or the near code's (far 39 % off)
    assert np.isclose(p["frame_distance_error_pct_per_code"]["max_abs"], 100 * (264 - 180) / 180)
    one = [264 / 180 - 1, 1 - 264 / 300] * 2 + [181.8 / 180 - 1, 1 - 181.8 / 300] * 2
    assert np.isclose(p["frame_distance_error_pct_per_code"]["mean_abs"], 100 * np.mean(one))


@pytest.mark.slow  # writes the 345 frames of the recording (tens of seconds on 2 loaded cores)
def test_the_two_code_recording_holds_both_codes_in_its_truth(tmp_path):
    path, info = live.make_two_code_recording(7, tmp_path)
    frames = read_recording(path).frames
    assert len(frames) == info["frames"] == round(sum(live.TWO_CODES_SCRIPT_S) * live.TWO_CODES_FPS)
    shown = [f for f in frames if f.truth and f.truth["codes"]]
    assert len(shown) == round(live.TWO_CODES_SCRIPT_S[1] * live.TWO_CODES_FPS)
    first = shown[0].truth
    assert first is not None and first["distances_mm"] == list(live.TWO_CODES_MM)
    assert first["distance_mm"] == min(live.TWO_CODES_MM) and math.isclose(
        first["t_s"], live.TWO_CODES_SCRIPT_S[0]
    )
    assert live.make_two_code_recording(7, tmp_path)[1]["cached"]
