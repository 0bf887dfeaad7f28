"""Distance refinement by fitting the decoded code's shadow (pipeline.refine)."""

import dataclasses
import math

import numpy as np
import pytest
import scipy.ndimage

from fzascan.bench.realistic import BAND_NM, effects
from fzascan.pipeline import scan as scan_module
from fzascan.pipeline.autofocus import FocusResult
from fzascan.pipeline.decode import Code
from fzascan.pipeline.depth import s_of_z, s_tolerance, z_of_s
from fzascan.pipeline.optics import PRESETS, CameraModel, transfer_function
from fzascan.pipeline.refine import (
    MAX_SCALE_CHANGE,
    SPECTRUM_SMOOTHING,
    UNCERTAINTY_STEP,
    FitUncertainty,
    Refinement,
    ShadowFit,
    _best_fit,
    _inner_products,
    code_object,
    padded_spectrum,
    refine_distance,
)
from fzascan.pipeline.scan import ScanOptions, prepare, scan
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render

TRUE_D = dataclasses.replace(
    PRESETS["paper-sim"], mask="binary", wavelength_band_nm=BAND_NM, mask_distance_mm=2.55
)
# bench.realistic's held-out optics (binary mask, 440-700 nm, d 2 % long, mask 50 um off,
# monitor pixels, ambient light) at 25 dB, 12-bit
EFFECTS = effects("gaussian-25dB")


def test_the_shadow_fit_removes_most_of_the_focus_search_bias():
    # frames whose focus search errs by 4-7 % (bench.realistic optics, the true d)
    focus, refined = [], []
    for version, z in [(1, 200), (1, 250), (2, 250), (3, 250)]:
        scene = qr_scene(
            f"K{version}{z}",
            float(z),
            version=version,
            ecc="LMQH"[version % 4],
            effects=EFFECTS,
            seed=version * 1000 + z + 7,
        )
        result = scan(render(scene)[0], TRUE_D, ScanOptions(confirm=False))
        refinement = result.quality.distance_refinement
        assert result.codes and refinement is not None
        assert refinement.start_mm == result.focus.distance_mm
        assert refinement.object == "modules" and abs(refinement.object_scale) <= MAX_SCALE_CHANGE
        focus.append(abs(result.focus.distance_mm - z) / z)
        refined.append(abs(result.distance_mm - z) / z)
    # measured: focus 7.2, 4.4, 3.9, 5.3 %; refined 1.5, 1.7, 0.5, 0.1 %
    assert np.mean(refined) < 0.25 * np.mean(focus)
    assert max(refined) < 0.025


def test_best_fit_projects_on_the_scale_derivative_within_its_bound():
    rng = np.random.default_rng(0)
    m0, m1 = rng.normal(size=(2, 500))
    m0 -= m0.mean()
    m1 -= m1.mean()
    models = np.stack([m0, m1])
    gram = models @ models.T
    for a in (0.0, 0.004, -0.007):
        b = 3.0 * (m0 + a * m1)
        fit, found = _best_fit(gram, models @ b, float(b @ b))
        assert fit == pytest.approx(1.0) and found == pytest.approx(a, abs=1e-9)
    b = m0 + 0.05 * m1  # beyond the bound: the bound, and a worse fit than the free one
    fit, found = _best_fit(gram, models @ b, float(b @ b))
    m = m0 + MAX_SCALE_CHANGE * m1
    assert found == MAX_SCALE_CHANGE and fit == pytest.approx(float(b @ m) ** 2 / float(m @ m) / float(b @ b))
    assert 0.9 < fit < 1.0
    fit, found = _best_fit(gram[:1, :1], models[:1] @ b, float(b @ b))  # no derivative: plain correlation
    assert found == 0.0 and fit == pytest.approx(float(b @ m0) ** 2 / float(m0 @ m0) / float(b @ b))


def test_inner_products_are_the_gram_matrix_of_the_rows():
    rows = np.random.default_rng(5).normal(size=(4, 1000))
    assert np.allclose(_inner_products(rows), rows @ rows.T, rtol=1e-12, atol=0)
    assert np.array_equal(_inner_products(rows[:1]), [[float(rows[0] @ rows[0])]])


@dataclasses.dataclass
class _Fitted:
    fit: ShadowFit
    args: tuple  # refine_distance's positional arguments for the same frame and code
    kwargs: dict  # and its keyword arguments
    focus_mm: float


def _shadow_fit(camera: CameraModel, effects_: list, z: float = 230.0) -> _Fitted:
    scene = qr_scene("PARSEVAL", z, version=2, camera=camera, effects=effects_, seed=11)
    frame = render(scene)[0]
    result = scan(frame, camera, ScanOptions(confirm=False, refine_distance=False, keep_images=True))
    assert result.codes and result.reconstruction is not None
    made = code_object(result.reconstruction, result.codes[0])
    assert made is not None and made[1] == "modules"
    prep = prepare(frame, camera, ScanOptions())
    b = prep.data.astype(np.float64)
    z0 = result.focus.distance_mm
    args = (prep.data, prep.camera)
    kwargs = {"reconstruction": result.reconstruction, "code": result.codes[0], "start_mm": z0}
    return _Fitted(ShadowFit(b - b.mean(), prep.camera, made[0]), args, kwargs, z0)


@pytest.mark.parametrize(
    "camera, effects_",
    [(PRESETS["paper-sim"], EFFECTS[-2:]), (TRUE_D, EFFECTS)],
    ids=["gabor", "binary-broadband"],
)
def test_shadow_fit_products_in_the_spectrum_equal_the_models_products(camera, effects_):
    """<b, m_k(s)> from the half spectrum (Parseval, factored transfer function, the band's
    contrast where the camera has one) is the product with the cropped, mean-free models the
    Gram matrix is made of."""
    fitted = _shadow_fit(camera, effects_)
    fit, z = fitted.fit, fitted.focus_mm
    for zz in (0.9 * z, z, 1.1 * z):
        s = (1.0 + fit.d / zz) ** 2
        exact = fit.models(s) @ fit.b
        assert np.allclose(fit.products(s), exact, rtol=2e-5, atol=0)


@pytest.mark.parametrize("camera", [PRESETS["paper-sim"], TRUE_D], ids=["gabor", "binary-broadband"])
def test_the_fits_transfer_functions_are_the_cameras(camera):
    """The fit's transfer function at s from its factors, and what the fit's uncertainty
    inverts, the mean of the transfer functions at s +- step and their central difference: as
    from the transfer functions themselves in float64 (with the band's contrast where the
    camera has one)."""
    shape = ShadowFit.padded_shape((128, 160))
    fit = ShadowFit(np.ones((128, 160)), camera, [np.zeros((128, 160), np.float32)])
    for z in (160.0, 260.0):
        s = s_of_z(fit.d, z)
        step = s_tolerance(s, UNCERTAINTY_STEP)
        upper, lower = (
            transfer_function(fit.camera, z_of_s(fit.d, s + h), shape, dtype=np.float64, include_dc=False)
            for h in (step, -step)
        )
        alone = transfer_function(fit.camera, z, shape, dtype=np.float64, include_dc=False)
        assert np.allclose(fit._transfer(s), alone, rtol=0, atol=2e-6 * np.abs(alone).max())
        mean, slope = fit._transfer_pair(s, step)
        assert mean.dtype == slope.dtype == np.float32 and mean.shape == upper.shape
        assert np.allclose(mean, 0.5 * (upper + lower), rtol=0, atol=2e-6 * np.abs(upper).max())
        exact = (upper - lower) / (2.0 * step)
        assert np.abs(exact).max() > 0
        # without a band the difference is taken in the factors (float64); with one, of the
        # two float32 products
        tolerance = 1e-6 if camera.wavelength_band_nm is None else 2e-4
        assert np.allclose(slope, exact, rtol=0, atol=tolerance * np.abs(exact).max())


def test_the_padded_spectrum_is_that_of_the_centred_canvas():
    """The fit's padded half spectrum, which transforms only the rows that are not zero, is
    the 2-D transform of the whole canvas with the image at its centre; an empty image's is
    zero."""
    rng = np.random.default_rng(3)
    image = np.zeros((96, 120))
    image[20:61, 30:90] = rng.normal(size=(41, 60))
    padded = ShadowFit.padded_shape(image.shape)
    canvas = np.zeros(padded)
    canvas[48:144, 60:180] = image
    exact = np.fft.rfft2(canvas)
    spectrum = padded_spectrum(image, padded)
    assert spectrum.dtype == np.complex64 and spectrum.shape == exact.shape
    assert np.allclose(spectrum, exact, rtol=0, atol=1e-5 * np.abs(exact).max())
    assert not np.any(padded_spectrum(np.zeros_like(image), padded))


def _uncertainty_from_the_models(
    fit: ShadowFit, s: float, a: float, *, step: float, curvature: float, cells: int, noise_sigma: float
) -> FitUncertainty:
    """ShadowFit.uncertainty's definition spelt out on the models at s +- step, each object's
    own inverse transform, and the vectors themselves."""
    b = fit.b
    hessian = 0.5 * float(b @ b) * curvature
    upper, lower = fit.models(s + step), fit.models(s - step)
    models, slopes = 0.5 * (upper + lower), (upper - lower) / (2.0 * step)
    shape, slope = models[0] + a * models[1], slopes[0] + a * slopes[1]
    alpha = float(shape @ b) / float(shape @ shape)
    basis = models if abs(a) < MAX_SCALE_CHANGE else shape[np.newaxis]
    gram = basis @ basis.T
    residual = b - np.linalg.solve(gram, basis @ b) @ basis
    g = alpha * (slope - np.linalg.solve(gram, basis @ slope) @ basis)
    rows, cols = fit.rows, fit.cols
    power = np.abs(np.fft.rfft2(residual.reshape(rows, cols))) ** 2
    power = scipy.ndimage.uniform_filter(power, size=SPECTRUM_SMOOTHING, mode=("wrap", "reflect"))
    weights = np.full(power.shape[1], 2.0)
    weights[0] = weights[-1] = 1.0  # an even width
    spectrum = np.abs(np.fft.rfft2(g.reshape(rows, cols))) ** 2
    n = float(rows * cols)
    noise = float(np.sum(power * spectrum * weights)) / (n * n) / hessian**2
    model = max(float(residual @ residual) - n * noise_sigma**2, 0.0) / cells * float(g @ g) / hessian**2
    g_s = alpha * (slope - float(shape @ slope) / float(shape @ shape) * shape)
    g_a = alpha * (models[1] - float(shape @ models[1]) / float(shape @ shape) * shape)
    valley = abs(float(g_s @ g_a) / float(g_s @ g_s) * a)
    return FitUncertainty(math.sqrt(noise), valley, math.sqrt(model))


@pytest.mark.parametrize(
    "camera, effects_",
    [(PRESETS["paper-sim"], EFFECTS[-2:]), (TRUE_D, EFFECTS)],
    ids=["gabor", "binary-broadband"],
)
def test_the_fits_uncertainty_is_its_definition_on_the_models(camera, effects_):
    """The uncertainty's three inverse transforms (objects and distances combined in the
    spectrum) and its products from one Gram matrix give each part as the models at s +- step
    do, with the scale free and on its bound."""
    fitted = _shadow_fit(camera, effects_)
    fit = fitted.fit
    s = s_of_z(fit.d, fitted.focus_mm)
    step = s_tolerance(s, UNCERTAINTY_STEP)
    for a in (0.004, -MAX_SCALE_CHANGE):
        args = {"step": step, "curvature": 50.0, "cells": 625, "noise_sigma": 0.5}
        parts = fit.uncertainty(s, a, **args)
        assert parts is not None
        exact = _uncertainty_from_the_models(fit, s, a, **args)
        assert exact.noise > 0 and exact.scale > 0 and exact.model > 0
        for got, want in zip(dataclasses.astuple(parts), dataclasses.astuple(exact), strict=True):
            assert got == pytest.approx(want, rel=1e-4)


def test_shadow_fit_ends_where_the_exact_objective_peaks():
    """The search with the interpolated Gram matrix ends where a dense scan of the exact
    objective (the models computed at every distance) peaks."""
    fitted = _shadow_fit(PRESETS["paper-sim"], EFFECTS[-2:])
    fit, z = fitted.fit, fitted.focus_mm
    b_norm2 = float(fit.b @ fit.b)
    zs = np.linspace(0.96 * z, 1.04 * z, 81)
    exact = []
    for zz in zs:
        m = fit.models((1.0 + fit.d / zz) ** 2)
        exact.append(_best_fit(m @ m.T, m @ fit.b, b_norm2)[0])
    k = int(np.argmax(exact))
    assert 0 < k < len(zs) - 1  # an interior peak
    refined = refine_distance(*fitted.args, **fitted.kwargs)
    assert refined is not None and refined.accepted
    assert abs(refined.distance_mm - float(zs[k])) <= float(zs[1] - zs[0])
    assert refined.correlation == pytest.approx(math.sqrt(max(exact)), abs=2e-4)


def test_without_refinement_the_distance_is_the_focus_searchs():
    scene = qr_scene("PLAIN", 250.0, version=2, effects=EFFECTS[-2:], seed=3)
    result = scan(render(scene)[0], PRESETS["paper-sim"], ScanOptions(confirm=False, refine_distance=False))
    assert result.codes and result.distance_mm == result.focus.distance_mm
    assert result.quality.distance_refinement is None


def test_code_object_needs_corners_and_area():
    image = np.zeros((64, 64))
    image[20:40, 20:40] = 1.0
    assert code_object(image, Code("x", "zbar", ())) is None
    assert code_object(image, Code("x", "zbar", ((10, 10), (11, 10), (11, 11), (10, 11)))) is None
    # a bright square has no QR function patterns: the thresholded pixels stand in
    made = code_object(image, Code("x", "zbar", ((22, 22), (37, 22), (37, 37), (22, 37))))
    assert made is not None and made[1] == "pixels" and len(made[0]) == 1
    obj = made[0][0]
    assert set(np.unique(obj)) <= {0.0, 1.0}
    assert obj[30, 30] == 1.0 and obj[5, 5] == 0.0  # bright inside, dark beyond the widened corners
    no_fit = refine_distance(
        np.zeros((64, 64)),
        PRESETS["paper-sim"].with_shape((64, 64)),
        reconstruction=image,
        code=Code("x", "zbar", ()),
        start_mm=200.0,
    )
    assert no_fit is None


def test_a_fit_that_runs_into_its_bound_starts_again_from_the_focus_curves_other_peak():
    # bench.hard's motion-1.5 frame 8 of seed 4242: the blurred code's focus curve peaks at
    # 170 mm (0.917) and, a hair higher, at 310 mm (0.928), where the code still reads; the fit
    # from 310 ran to the bound of its span (273 mm) and was rejected, leaving 84 % of error
    obj = SceneObject(kind="qr", distance_mm=168.0, side_mm=200.0, payload="HG08-3892", version=3, ecc="M")
    blur = {"name": "motion_blur", "length_modules": 1.5, "angle_deg": 314.4236690841054}
    noise = [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}]
    scene = Scene(camera=PRESETS["paper-sim"], objects=(obj,), effects=(blur, *noise), seed=4242723)
    result = scan(render(scene)[0], PRESETS["paper-sim"], ScanOptions(per_code_depth=False))
    assert [c.text for c in result.codes] == ["HG08-3892"]
    assert result.focus.distance_mm > 250  # the far peak: the case this covers
    refinement = result.quality.distance_refinement
    assert refinement is not None and refinement.accepted
    assert refinement.start_mm < 200  # from the other peak
    assert result.distance_source == "refined"
    assert abs(result.distance_mm - 168.0) / 168.0 < 0.02


def _refinement(z, correlation, accepted):
    return Refinement(z, z, 10, correlation, accepted, "modules", 0.0)


def test_the_restart_takes_an_interior_fit_no_worse_than_the_rejected_one(monkeypatch):
    focus = FocusResult(
        distance_mm=300.0,
        distances_mm=np.array([150.0, 170.0, 200.0, 250.0, 275.0, 300.0, 330.0]),
        scores=np.array([0.5, 0.93, 0.6, 0.91, 0.65, 0.95, 0.8]),
        planes_evaluated=7,
        strategy="sweep",
        metric="wtn",
    )
    rejected = _refinement(270.0, 0.70, False)
    tried = []

    def fit(data, camera, *, reconstruction, code, start_mm, gray=None, noise_sigma=None):
        tried.append(start_mm)
        return outcomes[start_mm]

    monkeypatch.setattr(scan_module, "refine_distance", fit)
    code = Code("x", "zbar", ())
    # peaks of about the found one's height (within COMPARABLE_PEAK): 170 first (the higher), then 250
    outcomes = {170.0: _refinement(168.0, 0.69, True), 250.0: _refinement(251.0, 0.72, True)}
    assert (
        scan_module._refine_from_other_peaks(
            None, None, recon=None, code=code, gray=None, focus=focus, rejected=rejected
        ).distance_mm
        == 251.0
    )
    assert tried == [170.0, 250.0]
    outcomes = {170.0: _refinement(168.0, 0.71, True), 250.0: _refinement(251.0, 0.72, True)}
    assert (
        scan_module._refine_from_other_peaks(
            None, None, recon=None, code=code, gray=None, focus=focus, rejected=rejected
        ).distance_mm
        == 168.0
    )
    # nothing interior and at least as good: the rejected fit stands
    outcomes = {170.0: _refinement(150.0, 0.80, False), 250.0: None}
    assert (
        scan_module._refine_from_other_peaks(
            None, None, recon=None, code=code, gray=None, focus=focus, rejected=rejected
        )
        is rejected
    )
    # a side peak well below the found one is not tried (a wrong camera model's curve: a fit
    # from a weak peak ended inside its span, 28 % off)
    tried.clear()
    weak = dataclasses.replace(focus, scores=np.array([0.5, 0.93, 0.6, 0.8, 0.65, 0.95, 0.8]))
    outcomes = {170.0: _refinement(168.0, 0.71, True), 250.0: _refinement(251.0, 0.72, True)}
    assert (
        scan_module._refine_from_other_peaks(
            None, None, recon=None, code=code, gray=None, focus=weak, rejected=rejected
        ).distance_mm
        == 168.0
    )
    assert tried == [170.0]
    assert 0.8 < scan_module.COMPARABLE_PEAK * 0.95 < 0.93  # 250 mm's 0.8 is below the bar, 170's 0.93 above


def test_a_fit_started_beyond_its_span_continues_past_the_bound():
    """A start farther from the code than the fit's span (the focus search at low light): one
    span runs to its bound and is not accepted; the search, started again from that bound,
    ends at the code with an uncertainty that covers it."""
    z = 240.0
    camera = PRESETS["paper-sim"]
    scene = qr_scene("BEYOND-SPAN", z, version=3, effects=EFFECTS[-2:], seed=9)
    frame = render(scene)[0]
    result = scan(frame, camera, ScanOptions(confirm=False, keep_images=True))
    assert result.codes and result.reconstruction is not None
    prep = prepare(frame, camera, ScanOptions())
    args = (prep.data, prep.camera)
    kw = {"reconstruction": result.reconstruction, "code": result.codes[0], "start_mm": 0.85 * z}
    alone = refine_distance(*args, **kw, extensions=0)
    assert alone is not None and not alone.accepted and alone.uncertainty_mm is None
    assert alone.distance_mm > 0.85 * z * 1.1  # ran to the span's far bound
    on = refine_distance(*args, **kw, noise_sigma=prep.noise.sigma)
    assert on is not None and on.accepted and on.start_mm == 0.85 * z
    assert abs(on.distance_mm - z) / z < 0.01
    assert on.uncertainty_mm is not None and abs(on.distance_mm - z) <= 3.0 * on.uncertainty_mm
    assert on.distance_mm == pytest.approx(result.distance_mm, rel=2e-3)  # where the scan's own fit ends
