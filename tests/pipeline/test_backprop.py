import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.backprop import BackPropagator
from fzascan.pipeline.operators import CircularConvolution, irfft2
from fzascan.pipeline.optics import (
    PRESETS,
    CameraModel,
    fringe_gain,
    fringe_transfer_function,
    transfer_function,
)


def test_backprop_is_the_scaled_adjoint_of_the_forward_model():
    cam = CameraModel(pitch_mm=0.01, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=(64, 48))
    rng = np.random.default_rng(0)
    frame = rng.standard_normal(cam.shape)
    z = 210.0
    fringe = CircularConvolution(transfer_function(cam, z, dtype=np.float64, include_dc=False), cam.shape)
    expected = fringe.adjoint(frame - frame.mean()) / fringe_gain(cam, z)
    got = BackPropagator(frame, cam, dtype=np.float64).refocus(z)
    np.testing.assert_allclose(got, expected, atol=1e-9)


def test_filter_has_no_dc_and_unit_scale():
    cam = PRESETS["paper-sim"]
    f = fringe_transfer_function(cam, 250.0, shape=cam.shape)
    assert np.array_equal(BackPropagator(np.zeros(cam.shape), cam).filter(250.0), f)
    assert f[0, 0] == 0.0
    # unit fringe gain; the truncated chirp's DFT ripples (Gibbs) by up to about a third
    assert 0.5 < np.max(np.abs(f)) <= 1.5


def test_point_source_refocuses_to_a_peak_at_its_position():
    cam = PRESETS["paper-sim"]
    obj = np.zeros(cam.shape)
    obj[140, 300] = 1.0
    frame = CircularConvolution(transfer_function(cam, 150.0, dtype=np.float64), cam.shape)(obj)
    bp = BackPropagator(frame, cam)
    assert np.unravel_index(np.argmax(bp.refocus(150.0)), cam.shape) == (140, 300)
    assert bp.refocus(150.0).max() > 2 * bp.refocus(400.0).max()


def test_rejects_non_2d():
    with pytest.raises(ValueError, match="2-D"):
        BackPropagator(np.zeros((2, 3, 4)), PRESETS["paper-sim"])


@pytest.mark.parametrize("band", [None, (440.0, 700.0)])
@pytest.mark.parametrize(("shape", "dtype"), [((128, 96), np.float32), ((67, 90), np.float64)])
def test_refocus_is_the_frame_filtered_by_the_filter(band, shape, dtype):
    """The compiled one-pass refocus against the spectrum times :meth:`filter` in numpy."""
    cam = dataclasses.replace(PRESETS["paper-sim"], wavelength_band_nm=band).with_shape(shape)
    frame = np.random.default_rng(3).random(shape)
    bp = BackPropagator(frame, cam, dtype=dtype)
    for z in (150.0, 260.0):
        expected = irfft2(bp.spectrum * bp.filter(z), shape)
        got = bp.refocus(z)
        assert got.dtype == expected.dtype
        np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5 * float(np.abs(expected).max()))
