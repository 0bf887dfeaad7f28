"""The uploads benchmark's own parts: the recording it shows the camera nothing with is
what the live path calls blank, and the memory it reads is the process's own."""

from __future__ import annotations

import os

import numpy as np

from fzascan.bench import uploads
from fzascan.drivers.recording import read_recording
from fzascan.pipeline.live import LiveOptions, scan_live
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions


def test_the_recording_of_nothing_is_blank_to_the_live_path(tmp_path):
    rec = read_recording(uploads.blank_recording(tmp_path / "blank", seed=3))
    cam = PRESETS["paper-sim"]
    paths = []
    for i in range(2):
        frame = np.asarray(rec.read(i))
        live = scan_live(frame, cam, ScanOptions(), live=LiveOptions(), track=None, moved=True)
        paths.append(live.result.path)
    assert paths == ["blank", "blank"]


def test_the_peak_memory_read_is_this_process_s_own():
    peak = uploads._peak_rss_mb(os.getpid())
    assert peak is not None and peak > 0
    hog = np.ones(64 * 2**20 // 8)  # 64 MB more, touched
    assert uploads._peak_rss_mb(os.getpid()) >= peak
    assert uploads._peak_rss_mb(os.getpid()) >= hog.nbytes / 2**20
