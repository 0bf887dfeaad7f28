"""The stream's track: adopted in frame order, refined, reset."""

from __future__ import annotations

import numpy as np

from fzascan.pipeline.live import LiveScan, Refined
from fzascan.pipeline.refine import Refinement
from fzascan.service.worker import TrackState

from .conftest import result_with, track


def test_a_new_measurement_is_adopted_and_a_frame_without_a_code_drops_it():
    tracks = TrackState()
    measured = track("X", sequence=1)
    assert tracks.adopt(LiveScan(result_with("X"), measured)) is False  # measured, not re-read
    assert tracks.current() == measured and tracks.tracked_on() is None
    assert tracks.adopt(LiveScan(result_with("X", path="tracked"), measured)) is True
    assert tracks.tracked_on() == 1
    assert tracks.adopt(LiveScan(result_with(), None)) is False
    assert tracks.current() is None and tracks.tracked_on() == 1  # the cue stays with its measurement


def test_a_refinement_lands_only_on_its_own_measurement_and_reset_starts_over():
    measured = track("X", sequence=1)
    tracks = TrackState(measured)
    fit = Refinement(distance_mm=205.0, start_mm=200.0, evaluations=9, correlation=0.9)
    tracks.land(measured, Refined(refinement=fit, recon=np.zeros((4, 4), np.float32)), 1)
    landed = tracks.current()
    assert landed is not None and landed.distance_mm == 205.0
    newer = track("X", sequence=9, distance_mm=250.0)
    tracks.reset(newer)
    tracks.land(measured, Refined(refinement=fit, recon=np.zeros((4, 4), np.float32)), 1)  # stale: ignored
    assert tracks.current() == newer
    tracks.reset()
    assert tracks.current() is None
