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
