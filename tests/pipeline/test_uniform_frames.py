"""A uniform frame: no shadow at all, so nothing to read, whatever the stream tracked before.

An 8-bit camera looking at nothing shows one grey level when its noise is below half a count
(the DFM 37UX178 at 60 fps, a still blank scene): the frame has neither fringes nor noise.
Such a frame is blank to the live path (cheap, no code), not a noise-free frame to scan in
full, and a track of the code that was in view before must not be read back from the warm
start into it.
"""

from __future__ import annotations

import numpy as np

from fzascan.pipeline.live import LiveOptions, next_track, scan_live
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]
OPTIONS = ScanOptions(keep_images=False, confirm=False)


def test_a_uniform_frame_after_a_tracked_code_is_blank_and_reads_nothing():
    code = qr_frame(230.0, 2, "M", "GONE", seed=11)
    first = scan_live(code, CAM, OPTIONS, live=LiveOptions(), track=None, moved=True, sequence=0)
    assert [c.text for c in first.result.codes] == ["GONE"]  # the positive control
    track = next_track(None, first)
    assert track is not None
    for level, dtype in ((224, np.uint8), (0, np.uint8), (4095, np.uint16)):
        uniform = np.full(code.shape, level, dtype=dtype)
        for moved in (False, True):
            live = scan_live(uniform, CAM, OPTIONS, live=LiveOptions(), track=track, moved=moved, sequence=1)
            assert live.result.path == "blank" and live.result.codes == []
            assert live.track is None and np.isfinite(live.result.distance_mm)


def test_a_uniform_frame_scanned_alone_reads_nothing_and_says_it_has_no_signal():
    uniform = np.full((512, 512), 224, dtype=np.uint8)
    result = scan(uniform, CAM, OPTIONS)
    assert result.codes == [] and np.isfinite(result.distance_mm)
    assert result.quality.noise.snr_db == -np.inf and result.to_dict()["quality"]["noise"]["snr_db"] is None
