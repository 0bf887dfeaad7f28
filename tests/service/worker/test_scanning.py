"""A taken frame's scan: an outcome always, a result or an error."""

from __future__ import annotations

import numpy as np

from fzascan.pipeline.live import LiveOptions
from fzascan.service.worker import Captured, Intake, TrackState, scan_taken
from fzascan.service.worker import scanning as scanning_module

from .conftest import CAM, OPTIONS, frame


def take(pixels: np.ndarray | None = None):
    intake = Intake(camera=CAM, options=OPTIONS, tracks=TrackState())
    return intake.take(Captured(frame(0, pixels), 0.0, 0.0), 0)


def test_a_frame_is_scanned_on_its_live_path_with_the_take_time_binning():
    outcome = scan_taken(take(), LiveOptions())
    assert outcome.error is None and outcome.scan is not None
    assert outcome.scan.result.path == "blank" and outcome.scan.result.binning == 1


def test_a_frame_not_taken_gives_its_error():
    outcome = scan_taken(take(np.zeros((0, 0), np.float32)), LiveOptions())
    assert outcome.scan is None and outcome.error is not None and "frame 0" in outcome.error


def test_a_scan_that_raises_gives_an_error_outcome(monkeypatch):
    def broken(*args, **kw):
        raise RuntimeError("kernel fault")

    monkeypatch.setattr(scanning_module, "scan_live", broken)
    outcome = scan_taken(take(), LiveOptions())
    assert outcome.scan is None and outcome.error == "scan failed: RuntimeError: kernel fault"


def test_a_stale_track_or_a_skipped_frame_is_never_re_read_on_the_track(monkeypatch):
    import dataclasses

    seen: list[bool] = []
    scan_live = scanning_module.scan_live

    def live(*args, moved: bool, **kw):
        seen.append(moved)
        return scan_live(*args, moved=moved, **kw)

    monkeypatch.setattr(scanning_module, "scan_live", live)
    intake = Intake(camera=CAM, options=OPTIONS, tracks=TrackState(), accumulate_frames=2)
    first = intake.take(Captured(frame(0), 0.0, 0.0), 0)
    still = intake.take(Captured(frame(1), 1.0, 1.0), 1)
    assert still.stack is not None and still.stack.reset is None and still.stack.motion is not None
    for taken in (first, still, dataclasses.replace(still, track_stale=True)):
        assert scan_taken(taken, LiveOptions()).scan is not None
    assert seen == [True, False, True]
    skipped = scan_taken(dataclasses.replace(still, skipped="clipped"), LiveOptions())
    assert skipped.scan is None and skipped.error is None and skipped.skipped == "clipped"
    assert len(seen) == 3  # not scanned
