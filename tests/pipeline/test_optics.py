import json
import math

import numpy as np
import pytest

from fzascan.pipeline.operators import CircularConvolution
from fzascan.pipeline.optics import (
    PRESETS,
    CameraModel,
    chirp_spectrum_1d,
    fringe_gain,
    get_camera,
    transfer_function,
)


def test_presets_match_the_paper_and_the_sensor():
    sim, dfm = PRESETS["paper-sim"], PRESETS["dfm37ux178"]
    assert (sim.pitch_mm, sim.shape, sim.zone_radius_mm, sim.mask_distance_mm) == (0.01, (512, 512), 0.3, 2.5)
    assert (dfm.pitch_mm, dfm.shape, dfm.bit_depth) == (0.0024, (2048, 3072), 12)


def test_shadow_radius_and_its_inverse():
    cam = PRESETS["paper-sim"]
    assert cam.shadow_zone_radius_mm(250.0) == pytest.approx(0.3 * (1 + 2.5 / 250.0))
    assert cam.distance_from_shadow_radius(cam.shadow_zone_radius_mm(187.0)) == pytest.approx(187.0)
    assert math.isinf(cam.distance_from_shadow_radius(0.3))


@pytest.mark.parametrize("z", [0.0, -5.0, float("nan"), float("inf")])
def test_bad_distances_are_refused(z):
    with pytest.raises(ValueError, match="distance"):
        PRESETS["paper-sim"].shadow_zone_radius_mm(z)


def test_camera_from_json_mapping_round_trip():
    cam = get_camera(json.loads(json.dumps(PRESETS["dfm37ux178"].to_dict())))
    assert cam == PRESETS["dfm37ux178"]
    minimal = get_camera({"pitch_mm": 0.005, "zone_radius_mm": 0.25, "mask_distance_mm": 3})
    assert minimal.shape == (512, 512) and minimal.mask == "gabor"


@pytest.mark.parametrize(
    "data, message",
    [
        ({"pitch_mm": 0.01, "zone_radius_mm": 0.3}, "lacks mask_distance_mm"),
        (
            {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "pitch": 1},
            "unknown keys: pitch",
        ),
        ({"pitch_mm": -1, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5}, "pitch_mm must be a positive"),
        ({"pitch_mm": "a", "zone_radius_mm": 0.3, "mask_distance_mm": 2.5}, "must be a number"),
        ({"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "mask": "x"}, "mask must be"),
        ({"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [0, 3]}, "shape"),
    ],
)
def test_invalid_camera_descriptions(data, message):
    with pytest.raises(ValueError, match=message):
        get_camera(data)


def test_unknown_preset():
    with pytest.raises(ValueError, match="unknown camera preset"):
        get_camera("nope")


def test_both_presets_sample_the_zone_pattern_spatially():
    for cam in PRESETS.values():
        assert cam.spatially_sampled(100.0) and cam.spatially_sampled(400.0)


def test_spatial_and_analytic_chirps_agree_at_the_sampling_limit():
    # r1'^2 / p^2 == N exactly: both constructions are adequate and equal (Gauss sum).
    n, pitch = 64, 0.01
    a = math.sqrt(n) * pitch
    spatial = chirp_spectrum_1d(n, pitch, a)  # n <= a^2/p^2: spatial branch
    u = np.fft.fftfreq(n, d=pitch)
    analytic = (a / pitch) * np.exp(1j * np.pi / 4) * np.exp(-1j * np.pi * a * a * u * u)
    np.testing.assert_allclose(spatial, analytic, atol=1e-9 * n)
    # Just above the limit the code takes the analytic branch, which must stay continuous.
    above = chirp_spectrum_1d(n, pitch, a * (1 - 1e-9))
    np.testing.assert_allclose(above, analytic, atol=1e-6 * n)


@pytest.mark.parametrize("shape", [(64, 64), (63, 80), (17, 5)])
def test_transfer_function_is_the_dft_of_the_sampled_shadow(shape):
    cam = CameraModel(pitch_mm=0.01, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=shape)
    z = 230.0
    a2 = cam.shadow_zone_radius_mm(z) ** 2
    iy = np.arange(shape[0])
    ix = np.arange(shape[1])
    y = np.where(iy <= shape[0] // 2, iy, iy - shape[0]) * cam.pitch_mm
    x = np.where(ix <= shape[1] // 2, ix, ix - shape[1]) * cam.pitch_mm
    shadow = 0.5 + 0.5 * np.cos(np.pi * (y[:, None] ** 2 + x[None, :] ** 2) / a2)
    expected = np.fft.rfft2(shadow)
    g = transfer_function(cam, z, dtype=np.float64)
    np.testing.assert_allclose(g, expected.real, atol=1e-9 * shadow.size)
    assert np.max(np.abs(expected.imag)) < 1e-9 * shadow.size  # real, as T is even


def test_transfer_function_mixed_domains_for_very_non_square_frames():
    cam = CameraModel(pitch_mm=0.02, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(8, 600))
    z = 300.0
    assert cam.sampling_ratio(z) < 600 and cam.sampling_ratio(z) > 8
    g = transfer_function(cam, z, dtype=np.float64)
    assert g.shape == (8, 301) and np.all(np.isfinite(g))
    # the analytic branch on the long axis is band-limited: |G| never exceeds the fringe gain
    assert np.max(np.abs(g[1:, 1:])) <= fringe_gain(cam, z) * (1 + 1e-9) * 2


def test_forward_model_of_a_point_is_the_shadow():
    cam = CameraModel(pitch_mm=0.01, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(96, 96))
    point = np.zeros(cam.shape)
    point[0, 0] = 1.0
    frame = CircularConvolution(transfer_function(cam, 200.0, dtype=np.float64), cam.shape)(point)
    assert frame[0, 0] == pytest.approx(1.0)
    a2 = cam.shadow_zone_radius_mm(200.0) ** 2
    assert frame[0, 7] == pytest.approx(0.5 + 0.5 * math.cos(math.pi * (0.07**2) / a2))


def test_binning_scales_pitch_and_shape():
    cam = PRESETS["dfm37ux178"].binned(4)
    assert cam.pitch_mm == pytest.approx(0.0096) and cam.shape == (512, 768)
    with pytest.raises(ValueError):
        cam.binned(0)


def test_wavelength_band_makes_the_transfer_function_diffraction_aware():
    base = {"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [64, 64]}
    geo = get_camera(base)
    band = get_camera({**base, "wavelength_band_nm": [440, 700], "wavelength_step_nm": 20})
    assert band.to_dict()["wavelength_band_nm"] == [440.0, 700.0]
    assert get_camera(band.to_dict()) == band
    from fzascan.pipeline.optics import diffraction_contrast

    z = 250.0
    g_geo = transfer_function(geo, z, dtype=np.float64, include_dc=False)
    g_band = transfer_function(band, z, dtype=np.float64, include_dc=False)
    fy = np.fft.fftfreq(64, d=0.01)[:, None]
    fx = np.fft.rfftfreq(64, d=0.01)[None, :]
    length = 2.5 * (1 + 2.5 / z)
    contrast = diffraction_contrast(fy**2 + fx**2, (440.0, 700.0), step_nm=20.0, length_mm=length)
    # the band average itself, summed directly: both tabulations agree with it to 2e-3
    lams = np.arange(440.0, 700.0 + 1e-9, 20.0) * 1e-6
    exact = np.mean([np.cos(np.pi * lam * length * (fy**2 + fx**2)) for lam in lams], axis=0)
    np.testing.assert_allclose(contrast, exact, atol=2e-3)
    np.testing.assert_allclose(g_band, g_geo * exact, atol=2e-3 * np.abs(g_geo).max())
    assert contrast[0, 0] == pytest.approx(1.0) and contrast.min() < 0.5  # it falls with frequency
    np.testing.assert_allclose(
        transfer_function(band, z, dtype=np.float64, diffraction=False),
        transfer_function(geo, z, dtype=np.float64),
    )
    with pytest.raises(ValueError, match="wavelength_band_nm"):
        get_camera({**base, "wavelength_band_nm": [700]})
    with pytest.raises(ValueError, match="wavelength_band_nm"):
        get_camera({**base, "wavelength_band_nm": [700, 440]})
