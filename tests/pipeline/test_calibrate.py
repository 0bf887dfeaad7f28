import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.calibrate import FrameMeasurement, _frames_to_fit, calibrate
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import scan
from fzascan.pipeline.sim import qr_scene, render

CAM = PRESETS["paper-sim"]
EFFECTS = [
    {"name": "mask_misalignment", "distance_error": 0.02},
    {"name": "gaussian_noise", "snr_db": 25},
    {"name": "quantize", "bits": 12},
]


def frames(distances, version=3, seed=0):
    return [
        render(
            qr_scene(
                "CAL",
                float(z),
                version=version,
                effects=EFFECTS,
                seed=seed + z,
            )
        )[0]
        for z in distances
    ]


def test_a_two_percent_error_in_d_is_calibrated_out():
    zs = [160, 200, 240, 280, 320]
    result = calibrate(frames(zs), zs, CAM)
    assert result.mask_distance_mm == pytest.approx(2.5 * 1.02, rel=0.01)  # true d, not the model's
    assert np.mean(result.distance_errors_after) < np.mean(result.distance_errors_before)
    both = calibrate(frames(zs), zs, CAM, fit_zone_radius=True)
    assert both.zone_radius_mm == pytest.approx(0.3, rel=0.01)
    # held-out frames, another version, at other distances: within 1 % on average once
    # calibrated (per frame the scan scatters by about 1 %: measured 1.13, 0.91, 0.57 and
    # 0.53 % here), and every frame better than before (2.78, 2.57, 1.11, 1.15 %)
    held_out = (180, 220, 260, 300)
    after = []
    for z, frame in zip(held_out, frames(held_out, version=4, seed=1), strict=True):
        before = abs(scan(frame, CAM).distance_mm - z) / z
        after.append(abs(scan(frame, result.camera).distance_mm - z) / z)
        assert after[-1] < before and after[-1] < 0.015
    assert np.mean(after) < 0.01


def test_the_mask_offset_is_measured_from_decoded_codes():
    effects = [
        {"name": "mask_misalignment", "shift_mm": [0.05, -0.03], "distance_error": 0.02},
        {"name": "gaussian_noise", "snr_db": 25},
    ]
    zs = [200, 300]
    shots = [
        render(
            qr_scene(
                "OFF",
                float(z),
                version=3,
                ecc="H",
                side_mm=150.0,
                effects=effects,
                seed=z,
            )
        )[0]
        for z in zs
    ]
    result = calibrate(shots, zs, CAM)
    assert result.mask_offset_mm is not None
    # one reconstruction pixel is 10 um; decoders place corners to about half a pixel
    np.testing.assert_allclose(result.mask_offset_mm, (0.05, -0.03), atol=0.008)
    assert result.to_dict()["mask_offset_mm"] == list(result.mask_offset_mm)
    centred = calibrate(frames([250]), [250], CAM)
    np.testing.assert_allclose(centred.mask_offset_mm, (0.0, 0.0), atol=0.008)


def test_bad_calibration_inputs():
    with pytest.raises(ValueError, match="as many"):
        calibrate([], [], CAM)
    with pytest.raises(ValueError, match="two or more"):
        calibrate(frames([200]), [200], CAM, fit_zone_radius=True)
    with pytest.raises(ValueError, match="positive"):
        calibrate(frames([200]), [-1], CAM)


def test_frames_with_a_fitted_distance_are_preferred_when_they_suffice():
    def m(refined):
        return FrameMeasurement(0.31, None, 1, refined)

    z = np.array([180.0, 180.0, 250.0, 320.0])
    np.testing.assert_array_equal(_frames_to_fit([m(True), m(False), m(True), m(False)], z, False), [0, 2])
    np.testing.assert_array_equal(_frames_to_fit([m(False)] * 4, z, False), [0, 1, 2, 3])
    # r1 as well needs two distances among them; one is not enough, so every frame is used
    np.testing.assert_array_equal(
        _frames_to_fit([m(True), m(True), m(False), m(False)], z, True), [0, 1, 2, 3]
    )
    np.testing.assert_array_equal(_frames_to_fit([m(True), m(False), m(False), m(True)], z, True), [0, 3])


def test_an_undecoded_frame_does_not_pull_a_band_camera_calibration():
    # a band camera refines decoded frames' distances; a frame without a code (here a blank
    # one, whose focus search lands anywhere) is left out of the fit when others decoded
    band = dataclasses.replace(CAM, mask="binary", wavelength_band_nm=(440.0, 700.0))
    optics = [{"name": "binary_mask"}, {"name": "broadband", "band_nm": [440, 700]}, *EFFECTS]
    zs = [200, 260]
    shots = [
        render(
            qr_scene(
                "BAND",
                float(z),
                version=2,
                effects=optics,
                seed=z,
            )
        )[0]
        for z in zs
    ]
    blank = np.random.default_rng(0).normal(2000.0, 20.0, shots[0].shape)
    result = calibrate([*shots, blank], [*zs, 230], band)
    assert result.frames_fitted == (0, 1)
    assert result.to_dict()["frames_fitted"] == [0, 1]
    assert result.mask_distance_mm == pytest.approx(2.55, rel=0.01)
