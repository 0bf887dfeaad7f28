"""A decoded QR symbol's module grid, located to a fraction of a pixel in its image.

The decoders return the symbol's four corners to about a pixel; that is enough to read the
code but not to model its shadow (pipeline.refine), whose fitted distance follows the drawn
symbol's scale closely (the README's table of design measurements has the figures). So:

1. **Version.** For every version whose modules would span at least
   :data:`MIN_MODULE_PX` pixels, the module centres are sampled through the corners'
   homography and correlated with the symbol's function patterns (three finder patterns with
   their separators, two timing patterns), in each of the four orientations; the best
   version and orientation win.
2. **Modules.** Each module is bright when its centre sample exceeds the midpoint of the
   function patterns' bright and dark means (a threshold from the symbol itself, not from the
   image's histogram, which the quiet zone and the twin image skew); function patterns take
   their known values. The quiet zone, :data:`QUIET_ZONE` modules around the symbol, is
   sampled and thresholded the same way: what the scene shows there is measured, not assumed.
3. **Alignment.** The module image is aligned to the image by OpenCV's enhanced correlation
   coefficient (``cv2.findTransformECC``, homography), from the corners' homography; the
   modules are then sampled again through the aligned one.

:meth:`ModuleGrid.render` draws the grid on a pixel grid with area integration (supersampled),
dark outside the quiet zone.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Iterable
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating[Any]]

#: Modules sampled around the symbol: the quiet zone (the standard asks for 4) and two more,
#: so that the grid also holds the quiet zone's outer edge where the scene has one.
QUIET_ZONE = 6
#: Smallest module (pixels) a version is tried at.
MIN_MODULE_PX = 1.5
#: Smallest correlation with the function patterns accepted as a located symbol.
MIN_TEMPLATE_CORRELATION = 0.5
#: Template pixels per module for the alignment, and its iteration limit.
ALIGN_UPSAMPLE = 4
ALIGN_ITERATIONS = 30


def symbol_size(version: int) -> int:
    """Modules per side of a QR symbol of ``version`` (1-40)."""
    return 17 + 4 * version


def function_patterns(n: int) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
    """The fixed modules of an ``n`` x ``n`` symbol (1 bright, 0 dark) and where they are:
    finder patterns, their separators and the timing patterns (alignment patterns, format and
    version information are left out: the first two vary, the third is version-specific)."""
    values = np.zeros((n, n), np.float32)
    known = np.zeros((n, n), bool)
    finder = np.zeros((9, 9), np.float32)  # with its separator ring, cropped at the symbol edge
    finder[:, :] = 1.0
    finder[1:8, 1:8] = 0.0
    finder[2:7, 2:7] = 1.0
    finder[3:6, 3:6] = 0.0
    for r, c in ((0, 0), (0, n - 7), (n - 7, 0)):
        rs, cs = slice(max(r - 1, 0), min(r + 8, n)), slice(max(c - 1, 0), min(c + 8, n))
        fr = slice(rs.start - (r - 1), rs.stop - (r - 1))
        fc = slice(cs.start - (c - 1), cs.stop - (c - 1))
        values[rs, cs] = finder[fr, fc]
        known[rs, cs] = True
    timing = np.arange(8, n - 8)
    values[6, timing] = (timing % 2).astype(np.float32)
    values[timing, 6] = (timing % 2).astype(np.float32)
    known[6, timing] = True
    known[timing, 6] = True
    return values, known


def order_corners(corners: npt.ArrayLike) -> FloatArray:
    """Four corners in a consistent turning order (by angle about their centre)."""
    c = np.asarray(corners, np.float64)
    centre = c.mean(axis=0)
    return c[np.argsort(np.arctan2(c[:, 1] - centre[1], c[:, 0] - centre[0]))]


def _symbol_corners(n: int) -> FloatArray:
    """The symbol's outer corners in module coordinates (the quiet zone before them), in the
    turning order of :func:`order_corners`."""
    q = QUIET_ZONE
    return np.array([[q, q], [q + n, q], [q + n, q + n], [q, q + n]], dtype=np.float64)


def _pixels_to_modules(per_module: int) -> FloatArray:
    """Homography from the pixels of a module image drawn ``per_module`` pixels a module
    (pixel k covers module coordinates [k, k + 1] / per_module) to module coordinates."""
    u = 1.0 / per_module
    return np.array([[u, 0, 0.5 * u], [0, u, 0.5 * u], [0, 0, 1.0]])


def _corner_homography(quad: FloatArray, n: int) -> FloatArray:
    """Module coordinates (x right, y down; the symbol from ``QUIET_ZONE`` to ``QUIET_ZONE + n``)
    to image pixel coordinates (pixel centres at integers; the decoders' corners lie on the
    symbol's outer edge, half a pixel before the first pixel's centre)."""
    src = _symbol_corners(n).astype(np.float32)
    return np.asarray(cv2.getPerspectiveTransform(src, (quad - 0.5).astype(np.float32)), dtype=np.float64)


def sample_centres(image: FloatArray, homography: FloatArray, m: int) -> FloatArray:
    """Mean of the image about the centre of each of ``m`` x ``m`` modules (four bilinear
    samples at +-1/8 module from it)."""
    offsets = np.array([0.375, 0.625])
    u = (np.arange(m)[:, None] + offsets[None, :]).ravel()
    uu, vv = np.meshgrid(u, u)
    pts = np.stack([uu.ravel(), vv.ravel()], axis=1).reshape(-1, 1, 2)
    xy = cv2.perspectiveTransform(pts, homography).reshape(2 * m, 2 * m, 2).astype(np.float32)
    samples = cv2.remap(
        np.asarray(image, np.float32),
        xy[..., 0],
        xy[..., 1],
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    return samples.reshape(m, 2, m, 2).mean(axis=(1, 3))


def _pattern_correlation(core: FloatArray, values: FloatArray, known: npt.NDArray[np.bool_]) -> float:
    a = core[known].astype(np.float64)
    b = values[known].astype(np.float64)
    a -= a.mean()
    b -= b.mean()
    den = math.sqrt(float(a @ a) * float(b @ b))
    return float(a @ b) / den if den > 0 else 0.0


@dataclasses.dataclass(frozen=True)
class ModuleGrid:
    """A located symbol: its version, its modules with the quiet zone (``modules``, 1 bright,
    0 dark, ``symbol_size(version) + 2 QUIET_ZONE`` square, in module coordinates), the
    homography from module coordinates to the image's pixel coordinates, the correlation of
    its sampled function patterns with the standard's, and the alignment's correlation
    (``None`` when the alignment did not converge and the corners' homography was kept)."""

    version: int
    modules: FloatArray = dataclasses.field(repr=False)
    homography: FloatArray = dataclasses.field(repr=False)
    pattern_correlation: float
    alignment: float | None  # None: the decoder's corners, unaligned (see locate)

    def scaled(self, factor: float) -> ModuleGrid:
        """The grid scaled by ``factor`` about its centre (in module coordinates)."""
        c = 0.5 * self.modules.shape[0]
        about = np.array([[factor, 0, c * (1 - factor)], [0, factor, c * (1 - factor)], [0, 0, 1.0]])
        return dataclasses.replace(self, homography=self.homography @ about)

    def render(self, shape: tuple[int, int], supersample: int = 4) -> FloatArray:
        """The modules on a ``shape`` pixel grid: the mean over each pixel of the module under
        it (``supersample`` points a side), 0 outside the grid."""
        rows, cols = shape
        m = self.modules.shape[0]
        # pixel k of the module array covers module coordinates [k, k + 1]: a nearest lookup
        # through this warp is the module under each point, edges exact
        to_modules = _pixels_to_modules(1)
        square = np.array([[[0, 0]], [[m, 0]], [[m, m]], [[0, m]]], dtype=np.float64)
        corners = np.asarray(cv2.perspectiveTransform(square, self.homography)).reshape(4, 2)
        out = np.zeros(shape, np.float32)
        if not np.all(np.isfinite(corners)):
            return out
        x0 = max(math.floor(corners[:, 0].min()) - 1, 0)
        y0 = max(math.floor(corners[:, 1].min()) - 1, 0)
        x1 = min(math.ceil(corners[:, 0].max()) + 2, cols)
        y1 = min(math.ceil(corners[:, 1].max()) + 2, rows)
        if x1 <= x0 or y1 <= y0:
            return out
        s = supersample
        # image pixel x (centre at integer) -> supersampled pixel X = s (x - x0 + 1/2) - 1/2
        to_super = np.array([[s, 0, s * (0.5 - x0) - 0.5], [0, s, s * (0.5 - y0) - 0.5], [0, 0, 1]])
        warp = to_super @ self.homography @ to_modules
        fine = cv2.warpPerspective(
            np.ascontiguousarray(self.modules, np.float32),
            warp,
            ((x1 - x0) * s, (y1 - y0) * s),
            flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0.0,
        )
        # the mean of each s x s block (OpenCV's area resampling at an integer factor)
        out[y0:y1, x0:x1] = cv2.resize(fine, (x1 - x0, y1 - y0), interpolation=cv2.INTER_AREA)
        return out


def _modules(image: FloatArray, *, homography: FloatArray, n: int, turn: int) -> tuple[FloatArray, float]:
    """Thresholded modules (function patterns set) and the pattern correlation."""
    q = QUIET_ZONE
    samples = sample_centres(image, homography, n + 2 * q)
    values, known = function_patterns(n)
    values, known = np.rot90(values, turn), np.rot90(known, turn)
    core = samples[q : q + n, q : q + n]
    corr = _pattern_correlation(core, values, known)
    bright = core[known & (values > 0.5)].mean()
    dark = core[known & (values < 0.5)].mean()
    modules = (samples > 0.5 * (bright + dark)).astype(np.float32)
    modules[q : q + n, q : q + n][known] = values[known]
    return modules, corr


def _best_version(
    img: FloatArray, *, quad: FloatArray, edge: float, versions: Iterable[int]
) -> tuple[float, int, int] | None:
    """(correlation, version, turn) of the best-correlating version and orientation."""
    best: tuple[float, int, int] | None = None
    for version in versions:
        n = symbol_size(version)
        if edge / n < MIN_MODULE_PX:
            break
        h = _corner_homography(quad, n)
        samples = sample_centres(img, h, n + 2 * QUIET_ZONE)
        core = samples[QUIET_ZONE : QUIET_ZONE + n, QUIET_ZONE : QUIET_ZONE + n]
        values, known = function_patterns(n)
        for turn in range(4):
            corr = _pattern_correlation(core, np.rot90(values, turn), np.rot90(known, turn))
            if best is None or corr > best[0]:
                best = (corr, version, turn)
    return best


def locate(
    image: npt.ArrayLike, corners: npt.ArrayLike, *, max_version: int = 40, version: int | None = None
) -> ModuleGrid | None:
    """The module grid of the symbol whose four ``corners`` (x, y, as the decoders give them)
    lie in ``image``; ``None`` when there are not four finite corners, the symbol is too small
    for version 1 at :data:`MIN_MODULE_PX`, or no version's function patterns correlate by
    :data:`MIN_TEMPLATE_CORRELATION`. ``version``, when a decoder reported it, is tried alone
    first (every version up to the symbol's pixel limit costs a resampling of the image);
    if its patterns do not correlate, every version is tried."""
    c = np.asarray(corners, np.float64)
    if c.shape != (4, 2) or not np.all(np.isfinite(c)):
        return None
    img = np.asarray(image, np.float32)
    quad = order_corners(c)
    edge = float(np.mean([np.hypot(*(quad[i] - quad[(i + 1) % 4])) for i in range(4)]))
    best = None
    if version is not None and 1 <= version <= max_version:
        best = _best_version(img, quad=quad, edge=edge, versions=(version,))
    if best is None or best[0] < MIN_TEMPLATE_CORRELATION:
        best = _best_version(img, quad=quad, edge=edge, versions=range(1, max_version + 1))
    if best is None or best[0] < MIN_TEMPLATE_CORRELATION:
        return None
    _, version, turn = best
    n = symbol_size(version)
    start = _corner_homography(quad, n)
    modules, start_corr = _modules(img, homography=start, n=n, turn=turn)
    homography, alignment = _align(img, modules, start)
    if alignment is not None:
        aligned_modules, corr = _modules(img, homography=homography, n=n, turn=turn)
        # an alignment that moved a corner by more than a module from the decoder's found
        # something else (the decoders place corners to about a pixel): keep the corners
        square = _symbol_corners(n).reshape(4, 1, 2)
        moved = np.linalg.norm(
            cv2.perspectiveTransform(square, homography) - cv2.perspectiveTransform(square, start), axis=2
        )
        if float(moved.max()) <= edge / n:
            return ModuleGrid(version, aligned_modules, homography, corr, alignment)
    return ModuleGrid(version, modules, start, start_corr, None)


def _align(image: FloatArray, modules: FloatArray, homography: FloatArray) -> tuple[FloatArray, float | None]:
    """ECC alignment of the module image to ``image``, starting from ``homography``."""
    up = ALIGN_UPSAMPLE
    template = np.kron(modules, np.ones((up, up), np.float32))
    to_modules = _pixels_to_modules(up)
    warp = (homography @ to_modules).astype(np.float32)
    warp /= warp[2, 2]
    std = float(image.std())
    if not (std > 0 and template.std() > 0):
        return homography, None
    target = ((image - image.mean()) / std).astype(np.float32)
    try:
        cc, found = cv2.findTransformECC(
            template,
            target,
            warp,
            cv2.MOTION_HOMOGRAPHY,
            (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, ALIGN_ITERATIONS, 1e-5),
            None,  # no mask; the overload without a filter size smooths with a 5 x 5 Gaussian
        )
    except cv2.error:
        return homography, None
    aligned = np.asarray(found, dtype=np.float64) @ np.linalg.inv(to_modules)
    if not np.all(np.isfinite(aligned)):
        return homography, None
    return aligned / aligned[2, 2], float(cc)
