import time

import numpy as np

from fzascan.drivers.sim import SimDriver
from fzascan.pipeline.sim import Scene


def test_sim_driver_renders_a_stream_with_truth():
    scene = Scene.from_dict(
        {
            "camera": {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [64, 64]},
            "objects": [{"kind": "qr", "payload": "S", "version": 1, "side_mm": 60, "distance_mm": 250}],
            "effects": [{"name": "gaussian_noise", "snr_db": 20}, {"name": "quantize", "bits": 12}],
        }
    )
    with SimDriver(scene, fps=50) as d:
        d.start()
        t = time.monotonic()
        frames = [d.read(1.0) for _ in range(4)]
        assert time.monotonic() - t >= 0.05
    assert frames[0].truth["codes"] == ["S"]
    assert not np.array_equal(frames[0].pixels, frames[1].pixels)  # fresh noise per frame
    assert [f.sequence for f in frames] == [0, 1, 2, 3]
