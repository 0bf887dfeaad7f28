"""How far a result's distance is trusted: ``distance_uncertainty_mm`` (pipeline.refine)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from fzascan.pipeline.live import LiveOptions, next_track, refined_track, scan_live
from fzascan.pipeline.multicode import code_shadow
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import (
    FOCUS_UNCERTAINTY,
    LOW_LIGHT_FOCUS_UNCERTAINTY,
    Refinement,
    code_object,
    distance_uncertainty_mm,
    focus_uncertainty_mm,
    refine_distance,
)
from fzascan.pipeline.scan import ScanOptions, prepare, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


@pytest.mark.parametrize(
    "z, version, ecc", [(170.0, 2, "M"), (230.0, 4, "Q"), (290.0, 3, "L"), (350.0, 5, "H")]
)
def test_the_fits_uncertainty_covers_the_distance_on_clean_frames_and_is_small_there(z, version, ecc):
    result = scan(qr_frame(z, version, ecc, f"U{version}{int(z)}", seed=int(z) + version), CAM)
    assert result.codes and result.distance_source == "refined"
    sigma = result.distance_uncertainty_mm
    assert sigma is not None and math.isfinite(sigma) and sigma > 0
    assert abs(result.distance_mm - z) <= 3.0 * sigma
    # far tighter than the focus search's bound
    assert sigma < 0.4 * FOCUS_UNCERTAINTY * result.distance_mm
    assert result.to_dict()["distance_uncertainty_mm"] == sigma


def test_a_focus_distance_carries_the_conservative_bound():
    z = 250.0
    result = scan(qr_frame(z, 3, "M", "FOCUS-ONLY", seed=5), CAM, ScanOptions(refine_distance=False))
    assert result.codes and result.distance_source == "focus"
    sigma = result.distance_uncertainty_mm
    assert sigma is not None and sigma >= FOCUS_UNCERTAINTY * result.distance_mm
    assert abs(result.distance_mm - z) <= 3.0 * sigma


def _fit(z: float, accepted: bool, uncertainty: float | None = None) -> Refinement:
    return Refinement(z, 200.0, 20, 0.5, accepted, "modules", 0.0, uncertainty)


def test_the_focus_bound_widens_to_other_peaks_and_to_where_a_failed_fit_ended():
    assert focus_uncertainty_mm(200.0, snr_db=10.0) == pytest.approx(FOCUS_UNCERTAINTY * 200.0)
    assert focus_uncertainty_mm(200.0, snr_db=-3.0) == pytest.approx(LOW_LIGHT_FOCUS_UNCERTAINTY * 200.0)
    # an unknown SNR takes the wider bound
    assert focus_uncertainty_mm(200.0, snr_db=math.nan) == pytest.approx(LOW_LIGHT_FOCUS_UNCERTAINTY * 200.0)
    assert focus_uncertainty_mm(200.0, snr_db=10.0, peaks_mm=[260.0, math.nan]) == pytest.approx(60.0)
    # a fit that ran to 245 mm and was not accepted: the truth may well lie that far
    rejected = _fit(245.0, accepted=False)
    assert distance_uncertainty_mm(200.0, refinement=rejected, snr_db=10.0) == pytest.approx(45.0)
    # an accepted fit's own uncertainty, where the distance is the fit's
    accepted = _fit(203.0, accepted=True, uncertainty=0.8)
    assert distance_uncertainty_mm(203.0, refinement=accepted, snr_db=10.0) == 0.8
    # an accepted fit without one counts as no fit: the focus's bound
    bare = _fit(203.0, accepted=True)
    assert distance_uncertainty_mm(203.0, refinement=bare, snr_db=10.0) == pytest.approx(
        FOCUS_UNCERTAINTY * 203.0
    )
    for bad in (math.nan, math.inf, 0.0, -5.0):
        assert focus_uncertainty_mm(bad, snr_db=10.0) is None


@pytest.mark.parametrize("name", ["zeros", "constant", "white-noise", "saturated-half"])
def test_degenerate_frames_give_a_defined_uncertainty(name):
    rng = np.random.default_rng(7)
    frames = {
        "zeros": np.zeros(CAM.shape),
        "constant": np.full(CAM.shape, 1234.0),
        "white-noise": rng.normal(1000.0, 30.0, CAM.shape),
        "saturated-half": np.where(np.arange(CAM.shape[1]) < CAM.shape[1] // 2, 4095.0, 0.0)[None, :]
        * np.ones((CAM.shape[0], 1)),
    }
    result = scan(frames[name], CAM)
    sigma = result.distance_uncertainty_mm
    assert sigma is None or (math.isfinite(sigma) and sigma > 0)
    assert result.to_dict()["distance_uncertainty_mm"] == sigma


def test_the_uncertainty_predicts_the_spread_of_fits_to_noisy_copies_of_the_model():
    """Frames that are the fit's own model plus white noise of a known level (no model
    error): the fitted distances scatter about the truth by what the uncertainty says."""
    z = 240.0
    frame = qr_frame(z, 3, "M", "SPREAD", noisy=False, seed=3)
    result = scan(frame, CAM, ScanOptions(keep_images=True, confirm=False))
    assert result.codes and result.reconstruction is not None
    made = code_object(result.reconstruction, result.codes[0])
    assert made is not None
    cam = prepare(frame, CAM, ScanOptions()).camera
    shadow = code_shadow(made[0], scale=0.0, camera=cam, distance_mm=z)
    sigma_noise = 3.0 * float(shadow.std())  # about -10 dB
    rng = np.random.default_rng(11)
    fitted, predicted = [], []
    for _ in range(8):
        noisy = (shadow + rng.normal(0.0, sigma_noise, shadow.shape)).astype(np.float32)
        fit = refine_distance(
            noisy,
            cam,
            reconstruction=result.reconstruction,
            code=result.codes[0],
            start_mm=z * 1.03,
            noise_sigma=sigma_noise,
        )
        assert fit is not None and fit.accepted and fit.uncertainty_mm is not None
        fitted.append(fit.distance_mm)
        predicted.append(fit.uncertainty_mm)
    spread = float(np.std(fitted, ddof=1))
    expected = float(np.mean(predicted))
    assert 0.5 * expected < spread < 2.0 * expected
    assert abs(float(np.mean(fitted)) - z) < 3.0 * expected


def test_tracked_results_carry_the_tracks_uncertainty():
    z = 200.0
    options = ScanOptions(keep_images=False, confirm=False)
    live = LiveOptions()
    first = scan_live(
        qr_frame(z, 3, "M", "TRACK-U", seed=21), CAM, options, live=live, track=None, moved=True, sequence=0
    )
    assert first.result.codes and first.result.distance_source == "focus" and first.track is not None
    focus_sigma = first.result.distance_uncertainty_mm
    assert focus_sigma is not None and focus_sigma >= FOCUS_UNCERTAINTY * first.result.distance_mm
    assert first.track.distance_uncertainty_mm == focus_sigma
    track = next_track(None, first)
    assert first.refine is not None
    refined = first.refine()
    track = refined_track(track, measured=first.track, refined=refined, sequence=0)
    assert track is not None and track.distance_source == "refined" and refined.refinement is not None
    assert track.distance_uncertainty_mm == refined.refinement.uncertainty_mm
    assert track.distance_uncertainty_mm is not None and track.distance_uncertainty_mm < focus_sigma
    second = scan_live(
        qr_frame(z, 3, "M", "TRACK-U", seed=22), CAM, options, live=live, track=track, moved=False, sequence=1
    )
    assert second.result.path == "tracked" and second.result.distance_source == "tracked"
    assert second.result.distance_uncertainty_mm == track.distance_uncertainty_mm
    assert abs(second.result.distance_mm - z) <= 3.0 * track.distance_uncertainty_mm
    # a blank frame measures nothing
    blank = np.full(CAM.shape, 1000.0) + np.random.default_rng(1).normal(0.0, 0.5, CAM.shape)
    nothing = scan_live(blank, CAM, options, live=live, track=track, moved=True, sequence=2)
    assert nothing.result.distance_source == "none" and nothing.result.distance_uncertainty_mm is None


def test_a_failed_fit_is_said_and_bounds_the_uncertainty(monkeypatch):
    """A fit that ran and was not accepted leaves the focus's distance, says so in the
    result's quality, and its end widens the uncertainty to cover it."""
    from fzascan.pipeline import scan as scan_module

    real = scan_module.refine_distance

    def on_the_bound(*args, **kwargs):
        fit = real(*args, **kwargs)
        assert fit is not None
        return dataclasses.replace(fit, distance_mm=fit.start_mm * 1.12, accepted=False, uncertainty_mm=None)

    monkeypatch.setattr(scan_module, "refine_distance", on_the_bound)
    result = scan(qr_frame(260.0, 2, "Q", "REJECTED", seed=4), CAM, ScanOptions(per_code_depth=False))
    fit = result.quality.distance_refinement
    assert result.codes and fit is not None and not fit.accepted
    assert result.distance_source == "focus" and result.distance_mm == result.focus.distance_mm
    assert result.to_dict()["quality"]["distance_refinement"]["accepted"] is False
    sigma = result.distance_uncertainty_mm
    assert sigma is not None and sigma >= abs(fit.distance_mm - result.distance_mm)
