"""Locating a decoded QR symbol's module grid (pipeline.qrgrid)."""

import cv2
import numpy as np
import pytest
import scipy.ndimage
import segno

from fzascan.pipeline.qrgrid import QUIET_ZONE, ModuleGrid, function_patterns, locate, symbol_size
from fzascan.pipeline.sim.qr import rasterize_cells
from tests.skips import missing


def symbol(version: int, payload: str = "FZA-GRID") -> np.ndarray:
    """Module matrix (1 bright) of a symbol without quiet zone."""
    return 1.0 - np.array(segno.make_qr(payload, version=version, error="M").matrix, dtype=np.float64)


@pytest.mark.parametrize("version", [1, 2, 5, 7, 10, 25])
def test_function_patterns_are_the_standards(version):
    n = symbol_size(version)
    values, known = function_patterns(n)
    assert values.shape == known.shape == (n, n)
    # 3 finders of 7 x 7 with their separators (3 x 15 modules), 2 timing patterns
    assert np.count_nonzero(known) == 3 * 49 + 3 * 15 + 2 * (n - 16)
    np.testing.assert_array_equal(values[known], symbol(version)[known])


def drawn(version: int, module_px: float, origin: tuple[float, float], shape=(256, 256), seed=0):
    """A symbol with its quiet zone, dark around it, drawn by exact box integration, blurred
    and noisy as a reconstruction is; its true outer corners (x, y) in pixel-centre
    coordinates."""
    n = symbol_size(version)
    cells = np.pad(symbol(version), 4, constant_values=1.0)
    m = cells.shape[0]
    edges_y = np.arange(shape[0] + 1, dtype=np.float64)
    edges_x = np.arange(shape[1] + 1, dtype=np.float64)
    centre = (origin[1] + 0.5 * m * module_px, origin[0] + 0.5 * m * module_px)
    image = rasterize_cells(
        cells, cell_mm=module_px, center_mm=centre, pixel_edges_y=edges_y, pixel_edges_x=edges_x
    )
    image = scipy.ndimage.gaussian_filter(image, 0.8)
    image += np.random.default_rng(seed).normal(0.0, 0.08, shape)
    x0, y0 = origin[0] + 4 * module_px - 0.5, origin[1] + 4 * module_px - 0.5
    side = n * module_px
    corners = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]])
    return image, corners, cells


@pytest.mark.parametrize(("version", "module_px"), [(1, 7.3), (3, 4.37), (6, 3.1)])
def test_locate_finds_version_modules_and_corners_to_a_fraction_of_a_pixel(version, module_px):
    image, corners, cells = drawn(version, module_px, (21.3, 17.8), seed=version)
    rng = np.random.default_rng(version)
    decoder_corners = corners + 0.5 + rng.uniform(-1.0, 1.0, corners.shape)  # edge coordinates, +-1 px
    grid = locate(image, decoder_corners[[2, 3, 0, 1]])  # any starting corner
    assert grid is not None
    assert grid.version == version
    assert grid.pattern_correlation > 0.9 and grid.alignment is not None
    n, q = symbol_size(version), QUIET_ZONE
    # the located grid's corners of the symbol, against the truth
    src = np.float64([[[q, q]], [[q + n, q]], [[q + n, q + n]], [[q, q + n]]])
    found = cv2.perspectiveTransform(src, grid.homography).reshape(4, 2)
    distance = np.min(np.linalg.norm(found[:, None, :] - corners[None, :, :], axis=2), axis=1)
    assert distance.max() < 0.15 * module_px + 0.1
    # modules: the symbol and its quiet zone as drawn, in some orientation; dark beyond it
    inner = grid.modules[q - 4 : q + n + 4, q - 4 : q + n + 4]
    assert any(np.array_equal(np.rot90(inner, k), cells) for k in range(4)) or any(
        np.array_equal(np.rot90(inner.T, k), cells) for k in range(4)
    )
    assert not grid.modules[: q - 4].any() and not grid.modules[q + n + 4 :].any()


@pytest.mark.parametrize("hint", [3, 5, 40, 0])
def test_a_version_hint_gives_the_same_grid_and_a_wrong_one_falls_back(hint):
    image, corners, _ = drawn(3, 4.37, (21.3, 17.8), seed=3)
    reference = locate(image, corners + 0.5)
    hinted = locate(image, corners + 0.5, version=hint)
    assert reference is not None and hinted is not None and hinted.version == reference.version == 3
    np.testing.assert_allclose(hinted.homography, reference.homography)


def test_zxing_reports_the_version_the_fit_can_start_from():
    from fzascan.pipeline.decode import decode_zxing, zxing_available

    if not zxing_available():
        missing("test dependency 'zxing-cpp' is not installed")
    image, _, _ = drawn(4, 5.0, (20.0, 20.0), seed=4)
    codes = decode_zxing(np.clip(image * 255, 0, 255).astype(np.uint8))
    assert [c.version for c in codes] == [4]


def test_render_integrates_module_areas():
    version = 1
    image, corners, _ = drawn(version, 3.0, (40.0, 40.0), shape=(160, 160))
    grid = locate(image, corners + 0.5)
    assert grid is not None
    # a grid 2 px a module, its modules on whole pixels: the drawing is the modules exactly
    m = grid.modules.shape[0]
    exact = ModuleGrid(
        grid.version, grid.modules, np.array([[2.0, 0, 9.5], [0, 2.0, 9.5], [0, 0, 1]]), 1.0, 1.0
    )
    out = exact.render((2 * m + 20, 2 * m + 20))
    np.testing.assert_allclose(out[10 : 10 + 2 * m, 10 : 10 + 2 * m], np.kron(grid.modules, np.ones((2, 2))))
    assert out[:10].sum() == 0 and out[:, :10].sum() == 0
    # half a pixel further: each border pixel is half covered
    shifted = ModuleGrid(
        grid.version, grid.modules, np.array([[2.0, 0, 10.0], [0, 2.0, 9.5], [0, 0, 1]]), 1.0, 1.0
    )
    out = shifted.render((2 * m + 20, 2 * m + 20), supersample=4)
    assert out.sum() == pytest.approx(4.0 * grid.modules.sum(), rel=1e-6)
    # scaling about the centre keeps the centre and scales the drawn area
    big = exact.scaled(1.1).render((2 * m + 40, 2 * m + 40), supersample=8)
    assert big.sum() == pytest.approx(4.0 * 1.21 * grid.modules.sum(), rel=0.01)


def test_locate_declines_what_is_not_a_symbol():
    rng = np.random.default_rng(4)
    noise = rng.normal(size=(128, 128))
    square = [(20.0, 20.0), (100.0, 20.0), (100.0, 100.0), (20.0, 100.0)]
    assert locate(noise, square) is None  # no function patterns
    assert locate(noise, square[:3]) is None
    assert locate(noise, [(20.0, 20.0), (float("nan"), 20.0), (100.0, 100.0), (20.0, 100.0)]) is None
    assert (
        locate(noise, [(20.0, 20.0), (40.0, 20.0), (40.0, 40.0), (20.0, 40.0)]) is None
    )  # under 1.5 px a module
    flat = np.zeros((128, 128))
    assert locate(flat, square) is None


def test_an_alignment_that_runs_off_by_more_than_a_module_is_not_used(monkeypatch):
    import fzascan.pipeline.qrgrid as qrgrid

    image, corners, _ = drawn(3, 4.37, (21.3, 17.8), seed=3)
    honest = locate(image, corners + 0.5)
    assert honest is not None and honest.alignment is not None

    def runaway(img, modules, start):  # what a bad ECC optimum looks like: 1.2 modules over
        shift = np.array([[1.0, 0, 1.2 * 4.37], [0, 1.0, 0], [0, 0, 1.0]])
        return shift @ start, 0.9

    monkeypatch.setattr(qrgrid, "_align", runaway)
    kept = locate(image, corners + 0.5)
    assert kept is not None and kept.alignment is None
    np.testing.assert_allclose(
        kept.homography, qrgrid._corner_homography(qrgrid.order_corners(corners + 0.5), 29)
    )
