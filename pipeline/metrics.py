"""Sharpness metrics for autofocus: larger means sharper.

The paper compares LAP, GRA, VAR, SMD, TOG and NoG and proposes the weighted W-T-N. Each
metric here maps a real 2-D image to a float. Composite metrics (W-T-N) are weighted sums of
base metrics *after* min-max normalising each base curve over the evaluated stack, so they
are defined on curves, not on single images; :data:`COMPOSITES` lists their weights.

Definitions (``g_x, g_y`` backward differences on the interior, ``E = g_x^2 + g_y^2``)
-------------------------------------------------------------------------------------
LAP  sum of the squared 4-neighbour Laplacian.
GRA  sum of the gradient magnitude ``sqrt(E)``.
VAR  variance of the intensity.
SMD  sum of moduli of differences ``|g_x| + |g_y|``.
TOG  Tamura coefficient of the gradient magnitude, ``sqrt(std(sqrt E) / mean(sqrt E))``
     (Memmolo et al. 2011), with both gradient components (the authors' code uses
     only the x-gradient). Zero for an image without gradient.
NoG  nuclear norm of the gradient energy image, ``||E||_*`` (sum of singular values; Guo et
     al. 2022). The authors' published code computes a different quantity,
     ``||g_x g_x + g_y g_y||_F`` with *matrix* products; it is kept as ``nog-authors``.
W-T-N  ``0.3752 TOG + 0.6134 NoG`` (the paper); ``wtn-authors`` is the code's
     ``0.4 TOG + 0.6 nog-authors``.

Cost of NoG
-----------
The exact nuclear norm needs an SVD, ``O(n^3)``, and would dominate a sweep, whose other
work per plane (one inverse FFT, the gradient) is ``O(n^2 log n)``. ``nog`` therefore sum-pools
``E`` by :data:`NOG_POOL` (more for frames larger than ``4 * NOG_MAX_SIDE``) before the
SVD; pooling with orthonormal averaging is a contraction,
so the pooled value is a lower bound of the exact one, and the benchmark compares the focus
each finds (``nog-exact`` is the unpooled reference).

Also registered: ``brenner`` (squared two-pixel differences) and ``tenengrad`` (squared Sobel
magnitude), the usual additions from the microscopy autofocus literature.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from . import kernels

FloatArray = npt.NDArray[np.floating[Any]]
Metric = Callable[[FloatArray], float]

#: Sum-pooling factor applied to the gradient energy image before NoG's SVD.
NOG_POOL = 4
#: Largest side of the pooled matrix whose SVD NoG computes.
NOG_MAX_SIDE = 160
#: Relative span below which a focus curve counts as flat.
FLAT_CURVE = 1e-5


def _gradients(img: FloatArray) -> tuple[FloatArray, FloatArray]:
    gx = img[1:, 1:] - img[1:, :-1]
    gy = img[1:, 1:] - img[:-1, 1:]
    return gx, gy


def _gradient_energy(img: FloatArray) -> FloatArray:
    gx, gy = _gradients(img)
    e = gx * gx
    e += gy * gy
    return e


def laplacian_energy(img: FloatArray) -> float:
    if min(img.shape) < 3:
        return 0.0
    lap = img[2:, 1:-1] + img[:-2, 1:-1] + img[1:-1, 2:] + img[1:-1, :-2] - 4.0 * img[1:-1, 1:-1]
    return float(np.sum(lap.astype(np.float64) ** 2))


def gradient_sum(img: FloatArray) -> float:
    if min(img.shape) < 2:
        return 0.0
    return float(np.sum(np.sqrt(_gradient_energy(img)), dtype=np.float64))


def variance(img: FloatArray) -> float:
    return float(np.var(img, dtype=np.float64))


def sum_modulus_difference(img: FloatArray) -> float:
    if min(img.shape) < 2:
        return 0.0
    gx, gy = _gradients(img)
    return float(np.sum(np.abs(gx), dtype=np.float64) + np.sum(np.abs(gy), dtype=np.float64))


def _nog_pool(shape: tuple[int, int]) -> int:
    """NoG's pooling factor for an image: at least :data:`NOG_POOL`, and enough that the SVD
    never exceeds :data:`NOG_MAX_SIDE`, so the cost stays O(n^2) for the pooling plus a
    bounded SVD whatever the frame size."""
    side = max(shape[0] - 1, shape[1] - 1)
    return max(NOG_POOL, -(-side // NOG_MAX_SIDE))


def _clamped_pool(shape: tuple[int, ...], pool: int) -> int:
    """``pool`` within the sides of the gradient image of a ``shape`` image."""
    return max(1, min(pool, shape[0] - 1, shape[1] - 1))


def gradient_statistics(img: FloatArray, pool: int) -> tuple[float, float, FloatArray]:
    """``(mean sqrt(E), mean E, E sum-pooled by pool)`` of the gradient energy image ``E``, in
    one compiled pass (:func:`pipeline.kernels.gradient_statistics`), float64 throughout;
    ``pool`` is clamped to the gradient image's sides (:func:`_clamped_pool`)."""
    rows, cols = img.shape
    pool = _clamped_pool(img.shape, pool)
    pooled = np.zeros(((rows - 1) // pool, (cols - 1) // pool), dtype=np.float64)
    s_mag, s_e = kernels.gradient_statistics(np.ascontiguousarray(img), pool, pooled)
    n = (rows - 1) * (cols - 1)
    return s_mag / n, s_e / n, pooled


def _tamura(mean_mag: float, mean_e: float) -> float:
    """``sqrt(std / mean)`` of the gradient magnitude from its first two moments
    (``mean(|g|^2) = mean(E)``)."""
    if not mean_mag > 0.0:
        return 0.0
    std = math.sqrt(max(mean_e - mean_mag * mean_mag, 0.0))
    return math.sqrt(std / mean_mag)


def tamura_of_gradient(img: FloatArray) -> float:
    if min(img.shape) < 2:
        return 0.0
    mean_mag, mean_e, _ = gradient_statistics(img, max(img.shape))  # coarsest pooling: TOG needs none
    return _tamura(mean_mag, mean_e)


def tamura_and_nuclear_norm_of_gradient(img: FloatArray) -> tuple[float, float]:
    """TOG and NoG of one image from one pass over its gradient (the W-T-N pair)."""
    if min(img.shape) < 2:
        return 0.0, 0.0
    pool = _clamped_pool(img.shape, _nog_pool(img.shape))
    mean_mag, mean_e, pooled = gradient_statistics(img, pool)
    return _tamura(mean_mag, mean_e), nuclear_norm(pooled) / pool


def nuclear_norm(matrix: FloatArray) -> float:
    """Sum of singular values, in float64, by the compiled kernel
    :func:`pipeline.kernels.nuclear_norm` (LAPACK's symmetric eigensolver on the smaller
    Gram matrix, outside the GIL)."""
    if matrix.size == 0 or not np.any(matrix):
        return 0.0
    m = np.ascontiguousarray(matrix, dtype=np.float64)
    if not np.isfinite(m).all():
        return float("nan")
    return float(kernels.nuclear_norm(m))


def nuclear_norm_of_gradient(img: FloatArray, pool: int | None = None) -> float:
    """``||E||_*`` of the gradient energy image, ``E`` sum-pooled by ``pool`` (default
    :func:`_nog_pool`) and divided by ``pool`` so that the value keeps its scale."""
    if min(img.shape) < 2:
        return 0.0
    pool = _clamped_pool(img.shape, _nog_pool(img.shape) if pool is None else pool)
    if pool == 1:
        return nuclear_norm(_gradient_energy(img))
    _, _, pooled = gradient_statistics(img, pool)
    return nuclear_norm(pooled) / pool


def nuclear_norm_of_gradient_exact(img: FloatArray) -> float:
    return nuclear_norm_of_gradient(img, pool=1)


def nog_authors(img: FloatArray) -> float:
    """The authors' code: ``||g_x g_x + g_y g_y||_F`` with matrix products (square images;
    a non-square image is cropped to its central square)."""
    if min(img.shape) < 2:
        return 0.0
    n = min(img.shape)
    r0, c0 = (img.shape[0] - n) // 2, (img.shape[1] - n) // 2
    sq = img[r0 : r0 + n, c0 : c0 + n].astype(np.float64)
    gx, gy = _gradients(sq)
    return float(np.linalg.norm(gx @ gx + gy @ gy))


def brenner(img: FloatArray) -> float:
    if min(img.shape) < 3:
        return 0.0
    dx = img[:, 2:] - img[:, :-2]
    dy = img[2:, :] - img[:-2, :]
    return float(np.sum(dx.astype(np.float64) ** 2) + np.sum(dy.astype(np.float64) ** 2))


def tenengrad(img: FloatArray) -> float:
    if min(img.shape) < 3:
        return 0.0
    src = np.ascontiguousarray(img, dtype=np.float32)
    sx = cv2.Sobel(src, cv2.CV_32F, 1, 0, ksize=3)
    sy = cv2.Sobel(src, cv2.CV_32F, 0, 1, ksize=3)
    return float(np.sum(sx.astype(np.float64) ** 2 + sy.astype(np.float64) ** 2))


METRICS: dict[str, Metric] = {
    "lap": laplacian_energy,
    "gra": gradient_sum,
    "var": variance,
    "smd": sum_modulus_difference,
    "tog": tamura_of_gradient,
    "nog": nuclear_norm_of_gradient,
    "nog-exact": nuclear_norm_of_gradient_exact,
    "nog-authors": nog_authors,
    "brenner": brenner,
    "tenengrad": tenengrad,
}

COMPOSITES: dict[str, dict[str, float]] = {
    "wtn": {"tog": 0.3752, "nog": 0.6134},
    "wtn-exact": {"tog": 0.3752, "nog-exact": 0.6134},
    "wtn-authors": {"tog": 0.4, "nog-authors": 0.6},
}

#: The paper's seven metrics, in its order.
PAPER_METRICS = ("lap", "gra", "var", "smd", "tog", "nog", "wtn")


def register_metric(name: str, fn: Metric) -> None:
    """Add a metric to the registry (larger must mean sharper)."""
    if name in METRICS or name in COMPOSITES:
        raise ValueError(f"metric {name!r} is already registered")
    METRICS[name] = fn


def metric_names() -> list[str]:
    return [*METRICS, *COMPOSITES]


def base_metrics(name: str) -> tuple[str, ...]:
    """The base metrics a (possibly composite) metric needs."""
    if name in COMPOSITES:
        return tuple(COMPOSITES[name])
    if name in METRICS:
        return (name,)
    raise ValueError(f"unknown focus metric {name!r}; known: {', '.join(metric_names())}")


def evaluate(names: tuple[str, ...], img: FloatArray) -> dict[str, float]:
    """Evaluate base metrics on one image (TOG and NoG together from one gradient pass)."""
    out: dict[str, float] = {}
    if "tog" in names and "nog" in names and METRICS["tog"] is tamura_of_gradient:
        out["tog"], out["nog"] = tamura_and_nuclear_norm_of_gradient(img)
    for n in names:
        if n not in out:
            out[n] = METRICS[n](img)
    return out


def minmax(values: npt.ArrayLike, lo: float | None = None, hi: float | None = None) -> FloatArray:
    """Min-max normalise to [0, 1] (by ``lo``/``hi`` when given); a flat curve maps to 0.

    Flat means a span below :data:`FLAT_CURVE` of the curve's magnitude: metrics of float32
    planes vary at that level from rounding alone, and normalising would blow it up to a
    full-height curve with an arbitrary peak.
    """
    v = np.asarray(values, dtype=np.float64)
    if v.size == 0:
        return v
    lo = float(np.min(v)) if lo is None else lo
    hi = float(np.max(v)) if hi is None else hi
    span = hi - lo
    if not span > FLAT_CURVE * max(abs(hi), abs(lo), 1e-300):
        return np.zeros_like(v)
    return (v - lo) / span


def combine(
    name: str,
    curves: Mapping[str, npt.ArrayLike],
    bounds: Mapping[str, tuple[float, float]] | None = None,
) -> FloatArray:
    """The curve of metric ``name`` from its base curves. Composites normalise each base
    curve by min-max over ``bounds`` (default: the curve itself) and weight them."""
    if name not in COMPOSITES:
        return np.asarray(curves[name], dtype=np.float64)
    total: FloatArray | None = None
    for base, weight in COMPOSITES[name].items():
        lo, hi = bounds[base] if bounds is not None else (None, None)
        part = weight * minmax(curves[base], lo, hi)
        total = part if total is None else total + part
    assert total is not None
    return total
