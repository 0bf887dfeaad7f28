"""Hard cases for the whole pipeline: each gives a finite, sensible result or a clear error.

Every test here (and in the whole suite) runs with numpy floating-point errors raised
(``tests/conftest.py``), so a NaN or an overflow cannot hide.

| # | case | expected | test |
|---|---|---|---|
| F1 | all-zero, constant, saturated frames | no code, finite distance and images | test_scan.py::test_degenerate_frames_give_a_defined_result |
| F2 | single hot pixel, negative values | same | same |
| F3 | NaN / inf pixels, 3-D, empty, complex, strings | InvalidFrameError naming why | test_scan.py::test_invalid_frames_are_refused_clearly |
| F4 | 1x1, 2x2, odd (101x77), prime, 3072x16 | defined result | test_scan.py::test_degenerate_frames_give_a_defined_result, test_odd_and_prime_sizes |
| F5 | 8-bit frame with a few grey levels of fringe signal | defined result; decodes when the fringes carry the code | test_few_grey_levels_still_decode |
| F6 | 16-bit frames at full scale | same as 12-bit | test_scale_invariance |
| F7 | random frames of random size and dtype | finite outputs, right shapes, no warnings | test_random_frames_property |
| O1 | object beyond the search range | range edge, after the sweep fallback | test_object_beyond_the_range |
| O2 | very close (z = 5 mm, r1' = 0.45 mm) and very far (z = 1e6 mm, r1' -> r1) | finite transfer function and BP | test_extreme_distances |
| O3 | r1'^2 / p^2 crossing N inside the search range | the transfer function switches domain smoothly; scan decodes | test_sampling_limit_inside_the_range |
| O4 | a frame with no object (noise only) | no code; focus flat or ambiguous | test_noise_only_frame |
| M1 | zero gradient (TOG divides by the mean gradient) | 0, not NaN | test_metrics.py::test_degenerate_images_score_finite |
| M2 | flat curves (min-max of a constant), ties | 0 curve; first maximum | test_metrics.py::test_minmax_of_a_flat_curve_is_zero, test_ties_pick_the_first_plane |
| M3 | peak at the range edge | sweep fallback | test_autofocus.py::test_fast_search_falls_back_to_the_sweep_at_the_range_edge |
| A1 | zeros of the transfer function (rings where G = 0) | x-step denominator >= mu |D|^2 > 0 off DC; noise gain <= sqrt(eta/mu)/2 | test_noise_gain_is_bounded_at_zeros_of_g |
| A2 | tau = 0 and tau huge | finite; tau huge gives a flat image | test_admm_extreme_parameters |
| A3 | mu, eta tiny and huge; beta at the ends of (0, 1.618) | finite, residual history finite | test_admm_extreme_parameters |
| A4 | many iterations | converges, stops on tolerance | test_admm.py::test_stops_on_tolerance |
| A5 | float32 against float64 | agree to 1e-3 relative | test_admm.py::test_float32_matches_float64 |
| A6 | warm start from a wrong distance | finite; still decodes after 20 iterations | test_warm_start_from_a_wrong_distance |
| A7 | consistent data: residuals -> 0 at O(1/k) or faster; inconsistent data: bounded | test_residual_rates, test_inconsistent_data_stays_bounded |
| D1 | all-black / all-white reconstruction, values outside [0, 1] | no code / stretched | test_decode.py::test_blank_and_degenerate_images_decode_to_nothing, test_values_outside_unit_range_are_stretched |
| D2 | inverted contrast, mirrored codes | decoded through the fallbacks | test_inverted_and_mirrored_codes |
| S1 | full 3072 x 2048 frame | binned, bounded SVD, no O(N^3) work | test_full_sensor_frame_stays_bounded |
| S2 | invariances: frame scale, object shift | same distance and text; shifted reconstruction | test_scale_invariance, test_shift_equivariance |
| C1 | `fzascan scan` on every hard frame | exit 0 with finite JSON, or 2 with one line | tests/service/test_cli.py::test_cli_on_every_hard_frame |
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from fzascan.pipeline import metrics as M
from fzascan.pipeline.admm import ADMMParams, TVDeconvolution, reconstruct, solve_tv_admm
from fzascan.pipeline.autofocus import fast_search, sweep
from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.decode import decode
from fzascan.pipeline.operators import CircularConvolution, laplacian_symbol
from fzascan.pipeline.optics import PRESETS, CameraModel, fringe_gain, transfer_function
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, render
from fzascan.pipeline.sim.qr import qr_modules
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


def _finite_result(result) -> None:
    assert math.isfinite(result.distance_mm)
    assert np.all(np.isfinite(result.focus.scores))
    assert result.reconstruction is not None and np.all(np.isfinite(result.reconstruction))
    for value in result.quality.to_dict().values():
        if isinstance(value, float):
            assert math.isfinite(value)


@pytest.mark.parametrize("shape", [(97, 97), (127, 64), (31, 211), (2, 3), (1, 7)])
def test_odd_and_prime_sizes(shape):
    frame = np.random.default_rng(0).integers(0, 4096, shape)
    result = scan(frame, CAM)
    _finite_result(result)
    # small crops of this camera record only coarse zones: auto-binning follows
    b = result.binning
    assert result.reconstruction.shape == (max(shape[0] // b, 1), max(shape[1] // b, 1))


def test_few_grey_levels_still_decode():
    frame = qr_frame(240.0, 2, "M", "few levels")
    lo, hi = frame.min(), frame.max()
    eight_bit = np.rint((frame - lo) / (hi - lo) * 12 + 100).astype(np.uint8)  # 13 grey levels
    assert len(np.unique(eight_bit)) <= 13
    result = scan(eight_bit, CAM)
    _finite_result(result)
    assert [c.text for c in result.codes] == ["few levels"]


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    rows=st.integers(1, 90),
    cols=st.integers(1, 90),
    dtype=st.sampled_from(["uint8", "uint16", "int32", "float32", "float64"]),
    seed=st.integers(0, 2**16),
)
def test_random_frames_property(rows, cols, dtype, seed):
    rng = np.random.default_rng(seed)
    if dtype.startswith("float"):
        frame = (rng.standard_normal((rows, cols)) * 10 ** rng.uniform(-3, 4)).astype(dtype)
    else:
        top = {"uint8": 255, "uint16": 65535, "int32": 2**20}[dtype]
        frame = rng.integers(0, top + 1, (rows, cols)).astype(dtype)
    result = scan(frame, CAM, ScanOptions(admm=ADMMParams(iterations=5), binning=1))
    _finite_result(result)
    r0, c0, w_rows, w_cols = result.window
    assert result.reconstruction.shape == (w_rows, w_cols) and result.codes == []
    assert 0 <= rows - w_rows <= 0.03 * rows and 0 <= cols - w_cols <= 0.03 * cols
    assert r0 == (rows - w_rows) // 2 and c0 == (cols - w_cols) // 2


def test_object_beyond_the_range():
    bp = BackPropagator(qr_frame(450.0, 2), CAM)
    result = fast_search(bp, metric="wtn", z_range_mm=(100.0, 400.0))
    assert result.strategy == "fast->sweep" and result.distance_mm == 400.0


@pytest.mark.parametrize("z", [5.0, 1e6])
def test_extreme_distances(z):
    g = transfer_function(CAM, z)
    assert np.all(np.isfinite(g))
    plane = BackPropagator(qr_frame(250.0, 2), CAM).refocus(z)
    assert np.all(np.isfinite(plane))
    assert CAM.shadow_zone_radius_mm(1e6) == pytest.approx(0.3, rel=1e-5)


def test_sampling_limit_inside_the_range():
    # 256 pixels with r1'^2 / p^2 = 256 at z = 214 mm: the transfer function changes domain
    # inside the search range
    pitch = 0.3 * (1 + 2.5 / 214.5) / 16
    camera = {"pitch_mm": pitch, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5, "shape": [256, 256]}
    cam = CameraModel.from_dict(camera)
    crossing = [
        z for z in np.arange(150, 350, 1.0) if cam.spatially_sampled(z) != cam.spatially_sampled(z + 1)
    ]
    assert crossing == [214.0]
    a, b = transfer_function(cam, 214.0, dtype=np.float64), transfer_function(cam, 215.0, dtype=np.float64)
    assert np.linalg.norm(a - b) / np.linalg.norm(a) < 0.5  # no jump between the two domains
    scene = Scene.from_dict(
        {
            "camera": camera,
            "objects": [
                {
                    "kind": "qr",
                    "payload": "limit",
                    "version": 1,
                    "ecc": "L",
                    "side_mm": 200,
                    "distance_mm": 230,
                }
            ],
            "effects": [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}],
        }
    )
    frame, _ = render(scene)
    result = scan(frame, cam)
    _finite_result(result)
    assert [c.text for c in result.codes] == ["limit"]


def test_noise_only_frame():
    frame = np.random.default_rng(4).normal(2000, 20, (512, 512))
    result = scan(frame, CAM)
    _finite_result(result)
    assert result.codes == []


def test_ties_pick_the_first_plane():
    curves = {"tog": np.array([1.0, 1.0, 1.0]), "nog": np.array([2.0, 5.0, 5.0])}
    assert int(np.argmax(M.combine("wtn", curves))) == 1


def test_noise_gain_is_bounded_at_zeros_of_g():
    # Per frequency, the fidelity part of the x-step maps b to eta G |D|^2 B / (|D|^2 (eta G^2 + mu)),
    # whose gain eta G / (eta G^2 + mu) peaks at sqrt(eta / mu) / 2 (at G = sqrt(mu / eta)),
    # however close G comes to zero: zeros of G lose information but never amplify noise.
    g = transfer_function(CAM, 250.0, include_dc=False, dtype=np.float64) / fringe_gain(CAM, 250.0)
    lap = laplacian_symbol(CAM.shape, np.float64)
    for eta, mu in ((1.0, 1.0), (100.0, 0.01), (0.01, 100.0)):
        denom = lap * (eta * g * g + mu)
        assert np.all(denom.ravel()[1:] >= mu * lap.ravel()[1:] * (1 - 1e-12))
        gain = np.abs(eta * g / (eta * g * g + mu))
        assert gain.max() <= math.sqrt(eta / mu) / 2 * (1 + 1e-9)
    assert np.min(np.abs(g)) < 1e-3  # the rings of zeros are really there


@pytest.mark.parametrize(
    "params",
    [
        ADMMParams(tau=0.0),
        ADMMParams(tau=1e6),
        ADMMParams(mu=1e-6, eta=1e-6),
        ADMMParams(mu=1e6, eta=1e6),
        ADMMParams(mu=1e-6, eta=1e6),
        ADMMParams(beta=1e-6),
        ADMMParams(beta=1.618),
    ],
)
def test_admm_extreme_parameters(params):
    result = reconstruct(qr_frame(250.0, 2), CAM, 250.0, params=params)
    assert result.status in ("max_iterations", "converged")
    assert np.all(np.isfinite(result.x))
    assert all(math.isfinite(h.objective) and math.isfinite(h.primal_residual) for h in result.history)
    if params.tau >= 1e6:
        assert np.ptp(result.x) < 1e-3 * max(np.ptp(reconstruct(qr_frame(250.0, 2), CAM, 250.0).x), 1e-12)


def test_warm_start_from_a_wrong_distance():
    frame = qr_frame(250.0, 3, "M", "warm")
    wrong = reconstruct(frame, CAM, 330.0).x
    result = scan(frame, CAM, x0=wrong)
    assert result.quality.warm_start is True
    assert [c.text for c in result.codes] == ["warm"]


def _consistent(tau):
    cam = CameraModel(pitch_mm=0.031, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(64, 64))
    rng = np.random.default_rng(9)
    x = np.kron(rng.integers(0, 2, (8, 8)), np.ones((8, 8))).astype(np.float64)
    g = transfer_function(cam, 220.0, dtype=np.float64, include_dc=False) / fringe_gain(cam, 220.0)
    b = CircularConvolution(g, cam.shape)(x)
    return TVDeconvolution(np.fft.rfft2(b), g, cam.shape, tau)


def test_residual_rates():
    result = solve_tv_admm(_consistent(0.01), ADMMParams(tau=0.01, iterations=400, tol=0.0))
    primal = np.array([h.primal_residual for h in result.history])
    # ADMM's residuals fall at least as O(1/k) (He & Yuan 2012): from k to 4k, by >= 2x
    for k in (25, 50, 100):
        assert primal[4 * k - 1] <= primal[k - 1] / 2


def test_inconsistent_data_stays_bounded():
    cam = CameraModel(pitch_mm=0.01, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(64, 64))
    noise = np.random.default_rng(2).standard_normal(cam.shape) * 1e3
    result = reconstruct(noise, cam, 200.0, params=ADMMParams(iterations=300, tol=0.0))
    obj = np.array([h.objective for h in result.history])
    assert np.all(np.isfinite(obj)) and obj.max() < 10 * obj[0] + 1
    assert np.all(np.isfinite(result.x)) and np.abs(result.x).max() < 1e3


def test_inverted_and_mirrored_codes():
    img = np.kron(1 - qr_modules("flip me", version=2, ecc="M"), np.ones((4, 4))).astype(np.float32)
    for variant in (1 - img, img[:, ::-1], (1 - img)[:, ::-1]):
        codes = decode(variant)
        assert [c.text for c in codes] == ["flip me"]
        xs = [x for x, _ in codes[0].corners]
        assert 0 <= min(xs) and max(xs) < img.shape[1]


def test_full_sensor_frame_stays_bounded(monkeypatch):
    # (its time is the benchmarks' to measure: their dfm37ux178 rows)
    import tracemalloc

    dfm = PRESETS["dfm37ux178"]
    frame = np.random.default_rng(1).integers(0, 4096, dfm.shape).astype(np.uint16)
    tracemalloc.start()
    result = scan(frame, dfm, ScanOptions(keep_images=False))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert result.binning == 5
    # a generous bound that only an unbounded buffer would break
    assert peak < 400e6
    # NoG's SVD stays bounded whatever the plane size: it factors the pooled gradient energy
    shapes = []
    nuclear_norm = M.nuclear_norm
    monkeypatch.setattr(M, "nuclear_norm", lambda m: shapes.append(m.shape) or nuclear_norm(m))
    big = np.random.default_rng(2).standard_normal((2048, 3072)).astype(np.float32)
    assert math.isfinite(M.nuclear_norm_of_gradient(big))
    assert len(shapes) == 1 and max(shapes[0]) <= 256, shapes  # not the 2048 x 3072 plane


def test_scale_invariance():
    frame = qr_frame(260.0, 4, "Q", "scale")
    base = scan(frame, CAM)
    for factor in (16.0, 1 / 64, 13.7):
        other = scan(frame * factor, CAM)
        assert other.distance_mm == pytest.approx(base.distance_mm, rel=1e-3)
        assert [c.text for c in other.codes] == ["scale"]


def test_shift_equivariance():
    frame = qr_frame(260.0, 3, "M", "shift")
    a = reconstruct(frame, CAM, 260.0).x
    b = reconstruct(np.roll(frame, (17, -40), axis=(0, 1)), CAM, 260.0).x
    np.testing.assert_allclose(b, np.roll(a, (17, -40), axis=(0, 1)), atol=1e-3 * np.abs(a).max())


def test_sweep_on_a_flat_frame_is_defined():
    result = sweep(BackPropagator(np.full((40, 40), 7.0), CAM), metric="wtn")
    assert result.distance_mm == 100.0 and np.all(result.scores == 0)
