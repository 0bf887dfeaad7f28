"""Warm-up: a frame of the size and pitch the scans see; failures never stop the service."""

from __future__ import annotations

import numpy as np

from fzascan.pipeline.live import LiveOptions
from fzascan.service.worker import bin_for_scan, warm_up_frame, warm_up_thread
from fzascan.service.worker import warmup as warmup_module

from .conftest import CAM, OPTIONS


def test_the_warm_up_frame_is_the_size_and_pitch_of_a_taken_frame():
    warm = warm_up_frame(CAM, OPTIONS)
    assert warm is not None
    taken = bin_for_scan(np.zeros(CAM.shape, np.float32), CAM, OPTIONS)
    assert warm.pixels.shape == taken.pixels.shape and warm.camera == taken.camera
    assert warm.pixels.dtype == np.float32


def test_a_camera_the_simulator_cannot_model_warms_up_on_its_first_frames(monkeypatch):
    import fzascan.pipeline.sim as sim

    def refuse(*args, **kw):
        raise ValueError("cannot model this camera")

    monkeypatch.setattr(sim, "render", refuse)
    assert warm_up_frame(CAM, OPTIONS) is None


def test_a_warm_up_scan_that_fails_is_contained(monkeypatch):
    calls: list[int] = []

    def broken(*args, **kw):
        calls.append(1)
        raise RuntimeError("no decoder")

    monkeypatch.setattr(warmup_module, "scan_live", broken)
    warm_up_thread(None, OPTIONS, LiveOptions())  # nothing to warm up on: nothing scanned
    assert calls == []
    warm_up_thread(warmup_module.WarmFrame(np.zeros((8, 8), np.float32), CAM), OPTIONS, LiveOptions())
    assert calls == [1]
