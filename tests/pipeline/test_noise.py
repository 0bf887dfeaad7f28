import numpy as np
import pytest

from fzascan.pipeline.noise import estimate_noise, fringe_limit
from fzascan.pipeline.operators import rfft2
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.sim import qr_scene, render

CAM = PRESETS["paper-sim"]
REALISTIC = [
    {"name": "binary_mask"},
    {"name": "broadband", "band_nm": [440, 700]},
    {"name": "ambient_light", "fraction": 0.5},
]


def spectrum(frame):
    f = np.asarray(frame, dtype=np.float32)
    return rfft2(f - f.mean())


@pytest.mark.parametrize("snr_db", [5.0, 15.0, 25.0])
@pytest.mark.parametrize("optics", [[], REALISTIC])
def test_snr_of_simulated_frames_is_read_back(snr_db, optics):
    effects = [*optics, {"name": "gaussian_noise", "snr_db": snr_db}]
    for z in (150.0, 300.0):
        frame, _ = render(
            qr_scene(
                "NOISE",
                z,
                version=3,
                effects=effects,
                seed=int(z),
            )
        )
        est = estimate_noise(spectrum(frame), frame.shape, CAM, frame=frame)
        assert est.method == "spectrum"
        assert est.snr_db == pytest.approx(snr_db, abs=1.5)


def test_white_noise_sigma_is_exact_and_the_fallback_agrees(rng):
    noise = 3.0 * rng.standard_normal((512, 512))
    est = estimate_noise(spectrum(noise), noise.shape, CAM, frame=noise)
    assert est.sigma == pytest.approx(3.0, rel=0.02)
    # a coarse pitch leaves no band beyond the fringes: the Haar fallback
    coarse = CAM.binned(8).with_shape((512, 512))
    assert fringe_limit(coarse, (512, 512)) * coarse.pitch_mm > 0.5 * np.sqrt(2)
    est = estimate_noise(spectrum(noise), noise.shape, coarse, frame=noise)
    assert est.method == "haar-mad" and est.sigma == pytest.approx(3.0, rel=0.03)


def test_degenerate_frames_give_defined_estimates():
    flat = np.full((64, 64), 7.0)
    est = estimate_noise(spectrum(flat), flat.shape, CAM, frame=flat)
    # a uniform frame has neither fringes nor noise: nothing to read, so no signal (a blank
    # frame to the live path, e.g. a still 8-bit camera whose noise is below half a count)
    assert est.sigma == 0.0 and est.snr_db == -np.inf and est.to_dict()["snr_db"] is None
    tiny = np.ones((3, 2))
    est = estimate_noise(spectrum(tiny), tiny.shape, CAM.binned(50).with_shape((3, 2)), frame=tiny)
    assert est.method == "none" and np.isnan(est.sigma)


def test_scan_reports_the_noise_level():
    from fzascan.pipeline.scan import ScanOptions, scan

    frame, _ = render(
        qr_scene(
            "NOISE",
            250.0,
            version=3,
            effects=[{"name": "gaussian_noise", "snr_db": 15}],
            seed=4,
        )
    )
    quality = scan(frame, CAM, ScanOptions(keep_images=False, confirm=False)).quality
    assert quality.noise.method == "spectrum"
    assert quality.noise.snr_db == pytest.approx(15.0, abs=1.5)
    assert quality.to_dict()["noise"] == quality.noise.to_dict()
