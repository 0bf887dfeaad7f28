import numpy as np
import pytest

from fzascan.pipeline.operators import (
    CircularConvolution,
    FiniteDifference,
    difference_symbols,
    dot_test,
    forward_difference,
    half_spectrum_weights,
    laplacian_symbol,
)
from fzascan.pipeline.optics import CameraModel, transfer_function

SHAPES = [(1, 1), (2, 2), (5, 7), (16, 16), (31, 64), (3, 128)]


def _operators(shape):
    cam = CameraModel(pitch_mm=0.01, zone_radius_mm=0.3, mask_distance_mm=2.5, shape=shape)
    g = transfer_function(cam, 250.0, dtype=np.float64)
    rng = np.random.default_rng(3)
    complex_g = rng.standard_normal(g.shape) + 1j * rng.standard_normal(g.shape)
    fza = CircularConvolution(g, shape)
    diff = FiniteDifference(shape)
    return {
        "fza": fza,
        "fza-complex": CircularConvolution(complex_g, shape),
        "diff": diff,
        "diff-after-fza": diff @ fza,
        "adjoint-of-diff": diff.H,
    }


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("name", ["fza", "fza-complex", "diff", "diff-after-fza", "adjoint-of-diff"])
def test_dot_test(shape, name):
    op = _operators(shape)[name]
    lhs, rhs = dot_test(op, np.random.default_rng(1))
    assert lhs == pytest.approx(rhs, rel=1e-10, abs=1e-10)


@pytest.mark.parametrize("shape", SHAPES)
def test_operators_are_linear(shape):
    rng = np.random.default_rng(2)
    for op in _operators(shape).values():
        x, y = rng.standard_normal(op.ishape), rng.standard_normal(op.ishape)
        np.testing.assert_allclose(op(2.0 * x - 3.0 * y), 2.0 * op(x) - 3.0 * op(y), atol=1e-9)


def test_shape_checks():
    op = FiniteDifference((4, 5))
    with pytest.raises(ValueError, match="expects shape"):
        op(np.zeros((5, 4)))
    with pytest.raises(ValueError, match="cannot compose"):
        FiniteDifference((4, 5)) @ FiniteDifference((4, 5))
    with pytest.raises(ValueError, match="does not fit"):
        CircularConvolution(np.zeros((4, 4)), (4, 5))


@pytest.mark.parametrize("shape", [(6, 6), (5, 9), (8, 1)])
def test_parseval_weights(shape):
    x = np.random.default_rng(0).standard_normal(shape)
    spec = np.fft.rfft2(x)
    assert np.sum(half_spectrum_weights(shape, np.float64) * np.abs(spec) ** 2) == pytest.approx(
        np.sum(x * x)
    )


@pytest.mark.parametrize("shape", [(6, 6), (5, 9)])
def test_difference_symbols_match_the_spatial_differences(shape):
    x = np.random.default_rng(0).standard_normal(shape)
    dy, dx = difference_symbols(shape, np.complex128)
    d = forward_difference(x)
    np.testing.assert_allclose(np.fft.irfft2(dy * np.fft.rfft2(x), s=shape), d[0], atol=1e-12)
    np.testing.assert_allclose(np.fft.irfft2(dx * np.fft.rfft2(x), s=shape), d[1], atol=1e-12)
    np.testing.assert_allclose(
        laplacian_symbol(shape, np.float64), np.abs(dy) ** 2 + np.abs(dx) ** 2, atol=1e-12
    )
