import numpy as np
import pytest
import scipy.linalg
import scipy.ndimage

from fzascan.pipeline import metrics as M


@pytest.fixture
def sharp_and_blurred():
    rng = np.random.default_rng(5)
    sharp = np.kron(rng.integers(0, 2, (24, 24)), np.ones((5, 5))).astype(np.float32)
    return sharp, scipy.ndimage.gaussian_filter(sharp, 2.0)


@pytest.mark.parametrize("name", sorted(M.METRICS))
def test_sharper_scores_higher(name, sharp_and_blurred):
    sharp, blurred = sharp_and_blurred
    assert M.METRICS[name](sharp) > M.METRICS[name](blurred)


@pytest.mark.parametrize("name", sorted(M.METRICS))
@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (1, 50), (7, 3)])
def test_degenerate_images_score_finite(name, shape):
    for img in (np.zeros(shape, np.float32), np.full(shape, 7.0, np.float32)):
        value = M.METRICS[name](img)
        assert np.isfinite(value)
        if name != "var":
            assert value == 0.0


def test_tog_without_gradient_is_zero_and_scale_free(sharp_and_blurred):
    sharp, _ = sharp_and_blurred
    assert M.tamura_of_gradient(np.ones((9, 9), np.float32)) == 0.0
    assert M.tamura_of_gradient(sharp * 1000) == pytest.approx(M.tamura_of_gradient(sharp), rel=1e-5)


def test_nog_exact_is_the_nuclear_norm_and_pooling_bounds_it(sharp_and_blurred):
    sharp, _ = sharp_and_blurred
    gx = sharp[1:, 1:] - sharp[1:, :-1]
    gy = sharp[1:, 1:] - sharp[:-1, 1:]
    energy = gx.astype(np.float64) ** 2 + gy.astype(np.float64) ** 2
    exact = np.sum(scipy.linalg.svdvals(energy))
    assert M.nuclear_norm_of_gradient_exact(sharp) == pytest.approx(exact, rel=1e-5)
    # sum-pooling by k then dividing by k is orthonormal averaging: a contraction
    assert M.nuclear_norm_of_gradient(sharp, pool=4) <= exact * (1 + 1e-6)


def test_authors_nog_uses_matrix_products(sharp_and_blurred):
    sharp, _ = sharp_and_blurred
    s = sharp.astype(np.float64)
    gx = s[1:, 1:] - s[1:, :-1]
    gy = s[1:, 1:] - s[:-1, 1:]
    assert M.nog_authors(sharp) == pytest.approx(np.linalg.norm(gx @ gx + gy @ gy))


def test_wtn_combines_minmax_normalised_curves():
    curves = {"tog": np.array([1.0, 2.0, 3.0]), "nog": np.array([10.0, 30.0, 20.0])}
    wtn = M.combine("wtn", curves)
    np.testing.assert_allclose(wtn, [0.0, 0.3752 * 0.5 + 0.6134, 0.3752 + 0.6134 * 0.5])


def test_minmax_of_a_flat_curve_is_zero():
    np.testing.assert_array_equal(M.minmax([3.0, 3.0, 3.0]), [0.0, 0.0, 0.0])


def test_registry():
    assert set(M.PAPER_METRICS) <= set(M.metric_names())
    with pytest.raises(ValueError, match="unknown focus metric"):
        M.base_metrics("sharpest")
    with pytest.raises(ValueError, match="already registered"):
        M.register_metric("lap", M.laplacian_energy)
    M.register_metric("test-abs-sum", lambda img: float(np.abs(img).sum()))
    try:
        assert M.base_metrics("test-abs-sum") == ("test-abs-sum",)
    finally:
        del M.METRICS["test-abs-sum"]


@pytest.mark.parametrize(
    ("shape", "pool"), [((64, 64), 4), ((61, 47), 4), ((37, 90), 3), ((9, 7), 2), ((33, 33), 32)]
)
def test_gradient_statistics_pass_matches_numpy(shape, pool):
    """The compiled one-pass statistics against the gradient energy image built in numpy,
    with sizes that leave partial blocks at the far edges (which pooling leaves out)."""
    img = np.random.default_rng(shape[0] * pool).standard_normal(shape).astype(np.float32)
    x = img.astype(np.float64)
    e = (x[1:, 1:] - x[1:, :-1]) ** 2 + (x[1:, 1:] - x[:-1, 1:]) ** 2
    mean_mag, mean_e, pooled = M.gradient_statistics(img, pool)
    rows, cols = (e.shape[0] // pool) * pool, (e.shape[1] // pool) * pool
    expected = e[:rows, :cols].reshape(rows // pool, pool, cols // pool, pool).sum(axis=(1, 3))
    assert mean_mag == pytest.approx(np.sqrt(e).mean(), rel=1e-12)
    assert mean_e == pytest.approx(e.mean(), rel=1e-12)
    np.testing.assert_allclose(pooled, expected, rtol=1e-12)
