"""Focus and regularisation from the frame's noise: noise-corrected search, the noise-only
excess of the focused plane, and tau relative to the signal."""

import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.autofocus import NoisePlanes, NoiseTrend, PlaneScorer, fast_search, noise_excess
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.noise import NoiseEstimate, estimate_noise, noise_frame
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import MIN_SIGNAL_SHARE, NOISE_CORRECTED_FOCUS_DB, ScanOptions, scan, signal_share
from fzascan.pipeline.sim import qr_scene, render

BAND = (440.0, 700.0)
CAM = dataclasses.replace(PRESETS["paper-sim"], mask="binary", wavelength_band_nm=BAND)
OPTICS = [
    {"name": "binary_mask"},
    {"name": "broadband", "band_nm": list(BAND)},
    {"name": "ambient_light", "fraction": 0.5},
]


def low_light_frame(version: int, z: float, photons: float = 5e4):
    effects = [*OPTICS, {"name": "shot_noise", "photons": photons}, {"name": "quantize", "bits": 12}]
    return render(
        qr_scene(
            f"N{version}{int(z)}",
            z,
            version=version,
            effects=effects,
            seed=version * 7 + int(z),
        )
    )[0]


def reference_for(frame):
    bp = BackPropagator(frame, CAM)
    est = estimate_noise(bp.spectrum, bp.shape, CAM, frame=frame)
    return bp, est, BackPropagator(noise_frame(frame.shape, sigma=est.sigma), CAM)


def test_the_noise_trend_rises_with_distance_and_fits_the_noise_planes():
    rng = np.random.default_rng(1)
    noise = BackPropagator(rng.normal(0, 5.0, (256, 256)), CAM)
    trend = NoiseTrend(noise, metric="wtn", z_range_mm=(100.0, 400.0))
    planes = NoisePlanes(noise, "wtn")
    near, far = trend.values(110.0), trend.values(390.0)
    assert far["tog"] > near["tog"] and far["nog"] > near["nog"]  # the passband grows with z
    for z in (130.0, 250.0, 370.0):
        for base, value in planes.values(z).items():
            assert trend.values(z)[base] == pytest.approx(value, rel=0.02)


def test_noise_corrected_search_stops_low_light_codes_focusing_at_the_far_end():
    # measured here: plain 370/294/215 mm for the 150 mm codes, corrected 161/123/107 mm
    plain, corrected = [], []
    for version, z in [(1, 150.0), (2, 150.0), (3, 150.0), (1, 250.0), (2, 250.0), (3, 250.0)]:
        frame = low_light_frame(version, z)
        bp, est, ref = reference_for(frame)
        assert est.snr_db < NOISE_CORRECTED_FOCUS_DB
        a = fast_search(bp, metric="wtn", z_range_mm=(100.0, 400.0))
        b = fast_search(
            bp,
            metric="wtn",
            z_range_mm=(100.0, 400.0),
            reference=NoiseTrend(ref, metric="wtn", z_range_mm=(100.0, 400.0)),
        )
        assert b.noise_corrected and not a.noise_corrected
        plain.append(abs(a.distance_mm - z) / z)
        corrected.append(abs(b.distance_mm - z) / z)
        if z == 150.0:
            assert b.distance_mm < 200.0  # not at the far end any more
    assert np.mean(corrected) < 0.5 * np.mean(plain)
    assert max(corrected) < 0.3


def test_pure_noise_is_noise_explained_and_a_code_is_not():
    rng = np.random.default_rng(2)
    noise_only = 800.0 + rng.normal(0.0, 30.0, (512, 512))
    code = low_light_frame(3, 250.0, photons=2e5)
    for frame, explained in ((noise_only, True), (code, False)):
        bp, _, ref = reference_for(frame)
        scorer = PlaneScorer(bp, "wtn", NoisePlanes(ref, "wtn"))
        focus = fast_search(bp, metric="wtn", z_range_mm=(100.0, 400.0))
        excess = noise_excess(scorer, focus.distance_mm)
        focus = dataclasses.replace(focus, signal_excess=excess)
        assert focus.noise_explained is explained
        assert focus.to_dict()["noise_explained"] is explained
    with pytest.raises(ValueError):
        noise_excess(PlaneScorer(bp, "wtn"), 200.0)


def test_scan_reports_focus_excess_and_scales_tau_with_the_signal_share():
    bright = scan(low_light_frame(3, 250.0, photons=1e9), CAM, ScanOptions(keep_images=False, confirm=False))
    dim = scan(low_light_frame(3, 250.0, photons=5e4), CAM, ScanOptions(keep_images=False, confirm=False))
    assert not bright.focus.noise_corrected and dim.focus.noise_corrected
    assert bright.focus.noise_explained is False and dim.focus.noise_explained is False
    assert dim.quality.tau < bright.quality.tau <= 0.3
    fixed = scan(
        low_light_frame(3, 250.0, photons=5e4),
        CAM,
        ScanOptions(keep_images=False, confirm=False, noise_scaled_tau=False),
    )
    assert fixed.quality.tau == 0.3


def test_signal_share():
    est = NoiseEstimate(sigma=1.0, fringe_rms=2.0, snr_db=4.8, method="spectrum", bins=1000)
    assert signal_share(est) == pytest.approx(np.sqrt(0.75))
    assert signal_share(dataclasses.replace(est, sigma=5.0)) == MIN_SIGNAL_SHARE
    assert signal_share(dataclasses.replace(est, sigma=float("nan"))) == 1.0
    assert signal_share(dataclasses.replace(est, fringe_rms=0.0, sigma=0.0)) == 1.0
