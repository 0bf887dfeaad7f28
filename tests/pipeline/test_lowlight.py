"""Low light: single frames at 5e4 photons, the low-passed focus search and the
ladder's ``smooth`` rung; neither invents a code where there is none."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np
import pytest
import scipy.ndimage

from fzascan.bench import hard, realistic
from fzascan.pipeline import prepared as prepared_module
from fzascan.pipeline import retry as retry_module
from fzascan.pipeline import scan as scan_module
from fzascan.pipeline.autofocus import (
    LOW_LIGHT_FOCUS_DB,
    LowPassPropagator,
    autofocus,
)
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.operators import LinearOperator, dot_test
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import refine_distance
from fzascan.pipeline.retry import (
    DEFAULT_RUNGS,
    RUNGS,
    SMOOTH_BELOW_SNR_DB,
    SMOOTH_SIGMAS_PX,
    SMOOTH_TAU_SIGMAS_PX,
    RetryOptions,
    smoothed,
)
from fzascan.pipeline.scan import ScanOptions, focus_prepared, prepare, scan
from fzascan.pipeline.sim import Scene, SceneObject, render
from tests.conftest import qr_frame

AWARE = realistic.cameras()["aware"]
SMALL = dataclasses.replace(AWARE, shape=(256, 256))
LOW_LIGHT = tuple(realistic.effects("shot-5e4"))
#: A bench.hard low-light frame (seed 1601) that the scan loses without the low-passed focus
#: and the smooth rung: a 160 mm code. (Frame 24, a 157 mm code, was this frame until the
#: simulator's band-edge fix re-rendered the frames: of the first 40 frames, 38 read before it
#: and after, the borderline ones 24 and 27 changing places.)
LOST_BEFORE = 35


@functools.lru_cache(maxsize=4)
def low_light_frame(index: int, photons: float = 5e4) -> tuple[np.ndarray, str, float]:
    spec = list(hard.frames_low_light(index + 1, 1601, photons))[index]
    ((payload, z),) = spec.codes
    frame, _ = render(spec.scene)
    frame.setflags(write=False)
    return frame, payload, z


def without_low_light_measures(monkeypatch: pytest.MonkeyPatch) -> ScanOptions:
    """Options and patches that scan as before: no low-passed focus, no smooth rung, no
    enlarged reads of the smooth-tau rung's images."""
    monkeypatch.setattr(prepared_module, "LOW_LIGHT_FOCUS_DB", -math.inf)
    monkeypatch.setattr(retry_module, "SMOOTH_UPSCALE", 1)
    return ScanOptions(retry=RetryOptions(rungs=tuple(r for r in DEFAULT_RUNGS if r != "smooth")))


def test_a_near_low_light_code_lost_before_now_decodes(monkeypatch):
    frame, payload, z = low_light_frame(LOST_BEFORE)
    result = scan(frame, AWARE)
    assert [c.text for c in result.codes] == [payload]
    assert abs(result.distance_mm - z) / z < 0.03  # the shadow fit's distance
    with monkeypatch.context() as patch:
        before = scan(frame, AWARE, without_low_light_measures(patch))
    assert before.codes == []


def low_light_spec_frame(seed: int, index: int) -> tuple[np.ndarray, str, float]:
    spec = list(hard.frames_low_light(index + 1, seed))[index]
    ((payload, z),) = spec.codes
    return render(spec.scene)[0], payload, z


@pytest.mark.parametrize(
    "seed, index, rung, lost_without",
    [
        # a 177 mm version-6 code: the smooth rung's image reads enlarged (and the narrower
        # low-pass of smooth-tau reads it too: it is lost only without both)
        (9106, 5, "smooth", [("upscale", "sigma")]),
        # a 251 mm version-6 code (modules of about 5 pixels): only the lowered weight's image
        # low-passed at the narrower sigma and enlarged reads it
        (9112, 29, "smooth-tau", [("upscale",), ("sigma",)]),
    ],
)
def test_low_light_version_6_codes_read_enlarged(monkeypatch, seed, index, rung, lost_without):
    frame, payload, z = low_light_spec_frame(seed, index)
    result = scan(frame, AWARE, ScanOptions(keep_images=False))
    assert [c.text for c in result.codes] == [payload]
    assert result.retry is not None and result.retry.rung == rung
    assert result.distance_source == "refined" and abs(result.distance_mm - z) / z < 0.05
    for off in lost_without:
        with monkeypatch.context() as patch:
            if "upscale" in off:
                patch.setattr(retry_module, "SMOOTH_UPSCALE", 1)
            if "sigma" in off:
                patch.setattr(retry_module, "SMOOTH_TAU_SIGMAS_PX", SMOOTH_SIGMAS_PX)
            assert scan(frame, AWARE, ScanOptions(keep_images=False)).codes == [], off


def test_the_smooth_tau_images_share_one_solver_run():
    rung = RUNGS["smooth-tau"]
    assert rung.shared and [rung.cost(i) for i in range(3)] == [1, 0, 0]
    assert [RUNGS["neighbours"].cost(i) for i in range(2)] == [1, 1]
    assert RUNGS["smooth"].cost(0) == 0


def test_the_low_passed_focus_finds_a_near_code_the_plain_one_misses():
    # at 2e4 photons (about -10 dB) a 160 mm code the plain search puts 64 % too far; over the
    # first 40 such frames the plain search's mean error is 20 %, the low-passed one's 4.5 %
    frame, _, z = low_light_frame(35, 2e4)
    prep = prepare(frame, AWARE, ScanOptions())
    assert prep.noise.snr_db < LOW_LIGHT_FOCUS_DB
    model_z = z / 1.02  # the model's d is 2 % short: its shadow matches the truth's there
    plain = autofocus(
        prep.propagator, strategy="fast", metric="wtn", z_range_mm=(100.0, 400.0), reference=prep.corrected
    )
    low = focus_prepared(prep, ScanOptions(), None)
    assert abs(plain.distance_mm - model_z) / model_z > 0.3
    assert abs(low.distance_mm - model_z) / model_z < 0.08
    assert low.signal_excess is not None and not low.noise_explained


def test_the_low_pass_is_the_plane_blurred():
    rng = np.random.default_rng(3)
    frame = rng.standard_normal(SMALL.shape).astype(np.float32)
    bp = BackPropagator(frame, SMALL)
    low = LowPassPropagator(bp, 1.5)
    assert low.spectrum is not bp.spectrum and low.spectrum.shape == bp.spectrum.shape
    plane = bp.refocus(200.0)
    # the spatial Gaussian on the periodic plane, truncated where it is below 1e-8
    blurred = scipy.ndimage.gaussian_filter(plane.astype(np.float64), 1.5, mode="wrap", truncate=6.0)
    assert np.allclose(low.refocus(200.0), blurred, atol=2e-3 * float(np.abs(plane).max()))
    with pytest.raises(ValueError, match="sigma"):
        LowPassPropagator(bp, 0.0)


class LowPassRefocus(LinearOperator):
    """frame -> low-passed back propagation at one distance (a real, even filter)."""

    def __init__(self, z: float, sigma_px: float) -> None:
        super().__init__(SMALL.shape, SMALL.shape)
        self.z, self.sigma = z, sigma_px

    def _apply(self, x):
        bp = BackPropagator(x, SMALL, dtype=np.float64)
        bp.spectrum[0, 0] = 0.0
        return LowPassPropagator(bp, self.sigma).refocus(self.z)

    def _adjoint(self, y):
        return self._apply(y)


@pytest.mark.parametrize("z", [150.0, 340.0])
def test_the_low_passed_refocus_is_self_adjoint(z):
    # BackPropagator removes the frame's mean, a projection, which is self-adjoint too
    lhs, rhs = dot_test(LowPassRefocus(z, 1.0), np.random.default_rng(int(z)))
    assert lhs == pytest.approx(rhs, rel=1e-9, abs=1e-9)


def test_frames_above_the_threshold_focus_as_before():
    cam = PRESETS["paper-sim"]
    prep = prepare(qr_frame(220.0), cam, ScanOptions())
    assert prep.noise.snr_db > LOW_LIGHT_FOCUS_DB
    planes, trend = prep.focus_planes
    assert planes is prep.propagator and trend is prep.corrected
    plain = autofocus(
        prep.propagator, strategy="fast", metric="wtn", z_range_mm=(100.0, 400.0), reference=prep.corrected
    )
    assert focus_prepared(prep, ScanOptions(), None).distance_mm == plain.distance_mm


@pytest.mark.parametrize(
    "image", [np.zeros((64, 64)), np.full((64, 64), 7.0), np.zeros((1, 1)), np.ones((33, 17)) * 1e30]
)
def test_smoothed_degenerate_images_are_finite(image):
    out = smoothed(image)
    assert out.shape == image.shape and np.isfinite(out).all()


def codeless_low_light(kind: str, seed: int) -> np.ndarray:
    """A frame without a code at 5e4 photons through the low-light optics (512 x 512: a
    smaller frame is binned to the zone plate's limit, where the noise estimate falls back to
    the Haar detail and the frame no longer reads as low light): a plain bright square,
    QR-like random cells without finder patterns, or a smooth texture."""
    rng = np.random.default_rng(seed)
    if kind == "flat":
        image = np.ones((4, 4))
    elif kind == "modules":
        image = (rng.random((29, 29)) > 0.5).astype(float)
    else:
        image = rng.random((10, 10))
    z = float(rng.integers(150, 351))
    obj = SceneObject(kind="image", distance_mm=z, side_mm=160.0, image=image)
    return render(Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=LOW_LIGHT, seed=seed))[0]


@pytest.mark.parametrize("kind, seed", [("flat", 1), ("modules", 1), ("smooth", 1)])
def test_no_code_from_a_low_light_frame_without_one(kind, seed):
    frame = codeless_low_light(kind, seed)
    result = scan(frame, AWARE)
    assert result.codes == []
    assert result.retry is not None
    # an object at low light: the smooth rungs ran on it and read nothing
    assert result.quality.noise.snr_db < SMOOTH_BELOW_SNR_DB and result.retry.skipped is None
    assert {"smooth", "smooth-tau"} <= {a.rung for a in result.retry.attempts}
    assert not any(a.read for a in result.retry.attempts)
    # smooth-tau's images are one solve: the budget's other runs went to the next rungs
    images = {a.rung: a.images for a in result.retry.attempts}
    assert images["smooth-tau"] == len(SMOOTH_TAU_SIGMAS_PX)
    assert result.retry.solver_runs == RetryOptions().solver_runs


@pytest.mark.parametrize("sigma", [2.0, 50.0, 400.0])
def test_no_code_from_white_noise_frames(sigma):
    # noise alone has no fringe signal: its SNR estimate is far below the blank threshold
    rng = np.random.default_rng(int(sigma))
    frame = np.clip(2000 + sigma * rng.standard_normal(SMALL.shape), 0, 4095)
    result = scan(frame, SMALL, ScanOptions(retry=RetryOptions(solver_runs=99)))
    assert result.codes == []
    assert result.retry is not None and result.retry.skipped in ("blank", "noise-explained")


def test_a_low_light_frame_focused_beyond_the_fits_span_gets_the_fits_distance():
    """bench.hard's low-light frame 31 of seed 9102: a 187 mm code the low-light focus puts 16 %
    near, more than the shadow fit's span. The fit from there climbed its objective's one broad
    peak to the span's bound and was rejected, and the decoded frame kept the focus's distance;
    started again from that bound it ends at the code, and the result says how far to trust it."""
    spec = list(hard.frames_low_light(32, 9102))[31]
    ((payload, z),) = spec.codes
    frame, _ = render(spec.scene)
    result = scan(frame, AWARE, ScanOptions(keep_images=True))
    assert [c.text for c in result.codes] == [payload]
    assert abs(result.focus.distance_mm - z) / z > 0.12  # the case this covers
    assert result.distance_source == "refined"
    assert abs(result.distance_mm - z) / z < 0.05
    sigma = result.distance_uncertainty_mm
    assert sigma is not None and math.isfinite(sigma) and 0 < sigma < 0.05 * z
    # the model's own distance for the code (its d is 2 % short) lies within the uncertainty
    assert abs(result.distance_mm - z / 1.02) <= 3.0 * sigma
    # one span alone is what lost it
    assert result.reconstruction is not None
    prep = prepare(frame, AWARE, ScanOptions())
    one = refine_distance(
        prep.data,
        prep.camera,
        reconstruction=result.reconstruction,
        code=result.codes[0],
        start_mm=result.focus.distance_mm,
        extensions=0,
    )
    assert one is not None and not one.accepted


def test_a_fit_that_lands_far_from_its_image_is_fitted_again_on_one_made_there(monkeypatch):
    """bench.hard's low-light frame 30 of seed 9105: a 228 mm code the focus puts at 180 mm.
    The fit from the image reconstructed there continues past its span and lands 5 % short;
    fitted again on an image reconstructed where it landed, the code's grid is sharp and the
    fit ends within 3 %."""
    spec = list(hard.frames_low_light(32, 9105))[30]
    ((payload, z),) = spec.codes
    frame, _ = render(spec.scene)
    result = scan(frame, AWARE, ScanOptions(keep_images=False))
    assert [c.text for c in result.codes] == [payload] and result.distance_source == "refined"
    assert abs(result.focus.distance_mm - z) / z > 0.15  # the case this covers
    assert abs(result.distance_mm - z) / z < 0.03
    # without the second fit this frame is the one more than 5 % off
    monkeypatch.setattr(scan_module, "REFIT_SHIFT", math.inf)
    once = scan(frame, AWARE, ScanOptions(keep_images=False))
    assert abs(once.distance_mm - z) / z > 0.05
