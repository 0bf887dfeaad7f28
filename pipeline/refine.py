"""Distance refinement from a decoded code: fit the forward model of the known object.

Sharpness metrics on back-propagated planes peak a few per cent away from the true distance,
by an amount that depends on the code (its size, its layout, how its shadow is cut by the
sensor's edge) and grows with broadband diffraction; noise-free frames show it as well, and
every metric tried agrees with it. Once a code has decoded, the object is known far better
than any metric knows it: its module grid, located in the reconstruction to a fraction of a
pixel (pipeline.qrgrid), is the code's pattern, and outside the grid (quiet zone and two more
modules) the object is taken as dark. The distance is then the one whose shadow of that object
best explains the frame:

    z* = argmax_z max_a  <b, m(z, a)>^2 / ||m(z, a)||^2,
    m(z, a) = crop(T_z * pad(o + a do/da)) - mean

with ``b`` the frame about its mean, ``T_z`` the camera's zone pattern (its diffraction model
included), ``o`` the drawn grid and ``do/da`` its derivative with respect to the grid's scale
about its centre. The scale is fitted because the frame barely tells it from the distance
(half a pixel of scale at a code's corners moves the fitted distance by several per cent);
linearised, the best ``a`` for each z is a 2 x 2 least-squares solve (bounded by
:data:`MAX_SCALE_CHANGE`). The convolution is linear, on a grid padded to (at least) twice the
frame and cropped back, because the real shadow of an off-centre point is cut by the sensor's
edge and not wrapped around it as the circular model of ADMM assumes: that cut is one of the
biases of the metrics. The search is a bounded Brent in ``s = (1 + d/z)^2`` (pipeline.depth)
within ``span`` of the focus search's distance; :class:`ShadowFit` says how each step avoids
an inverse transform. Where no grid is found (a symbol too small, corners off), the
reconstruction's pixels thresholded inside the widened corners stand in, without the scale
term. The mask's 3rd and 5th harmonics are left out of the fit's transfer function: with the
located grid they did not lower the scan's error. The README's table of design measurements
has the figures behind each choice.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import math
from collections.abc import Callable, Sequence
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import scipy.fft
import scipy.ndimage
import scipy.optimize

from . import kernels
from .autofocus import LOW_LIGHT_FOCUS_DB
from .cores import helper, map_split
from .decode import Code, decode_zxing, to_gray8, zxing_available
from .depth import s_of_z, s_tolerance, z_of_s
from .operators import fft, ifft, irfft, rfft, rfft2
from .optics import CameraModel, transfer_factors
from .qrgrid import QUIET_ZONE, locate, symbol_size

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complexfloating[Any, Any]]

#: The decoder's corners are the symbol's; the quiet zone (4 modules) lies beyond them.
QUIET_ZONE_EXPAND = 1.5
#: The module grid's scale is fitted with the distance, within +-MAX_SCALE_CHANGE of the grid
#: located in the reconstruction, linearised with a central difference of +-SCALE_STEP.
MAX_SCALE_CHANGE = 0.01
SCALE_STEP = 0.004
#: Smallest code region (pixels) worth fitting.
MIN_CODE_PIXELS = 64
#: The fit's uncertainty (:meth:`ShadowFit.uncertainty`): the slope of the model in distance
#: as a central difference of this relative step in ``z``, and the residual's power spectrum
#: smoothed over this many frequency bins a side.
UNCERTAINTY_STEP = 2e-3
SPECTRUM_SMOOTHING = 9
#: The profiled objective's curvature at the fit's end: a central difference of this relative
#: step in ``z`` (its peak is broad: a step of the models' own would read rounding).
PROFILE_STEP = 1e-2
#: The fewest module cells, quiet zone included, a QR symbol's object has (version 1): what
#: the model error of an object without a located grid is spread over
#: (:meth:`ShadowFit.uncertainty`).
MIN_CELLS = (symbol_size(1) + 2 * QUIET_ZONE) ** 2

#: What the fit took as the code's object: its module grid located in the reconstruction
#: ("modules"), or the reconstruction's pixels thresholded where no grid was found ("pixels").
FitObject = Literal["modules", "pixels"]


@dataclasses.dataclass(frozen=True)
class Refinement:
    """The refined distance, where the search started, the model evaluations it took, the
    normalised correlation of the frame with the fitted model (1: a perfect fit), and
    whether it is accepted: a fit that ends on the bound of its search has no interior
    optimum (a small noise-free code can run to the bound) and is not used."""

    distance_mm: float
    start_mm: float
    evaluations: int
    correlation: float
    accepted: bool = True
    object: FitObject = "modules"
    object_scale: float = 0.0
    #: the fitted distance's standard uncertainty (mm, :meth:`ShadowFit.uncertainty`); ``None``
    #: where it could not be estimated or the fit is not accepted. The published record carries
    #: it as the result's ``distance_uncertainty_mm``, not in the fit's own record.
    uncertainty_mm: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "distance_mm": self.distance_mm,
            "start_mm": self.start_mm,
            "evaluations": self.evaluations,
            "correlation": round(self.correlation, 4),
            "accepted": self.accepted,
            "object": self.object,
            "object_scale": round(self.object_scale, 5),
        }


@dataclasses.dataclass(frozen=True)
class FitUncertainty:
    """The parts of a fit's standard uncertainty in ``s`` (:meth:`ShadowFit.uncertainty`):
    the noise's, the scale's and the model's; they add in quadrature."""

    noise: float
    scale: float
    model: float

    @property
    def total(self) -> float:
        return math.sqrt(self.noise**2 + self.scale**2 + self.model**2)


def _version(reconstruction: FloatArray, code: Code, gray: npt.NDArray[np.uint8] | None = None) -> int | None:
    """The code's QR version: the decoder's, or zxing-cpp's reading of the same image
    (``gray``, its 8-bit form, where the caller has it), which is cheaper than resampling the
    image for every candidate version."""
    if code.version is not None or not zxing_available():
        return code.version
    for other in decode_zxing(to_gray8(reconstruction) if gray is None else gray):
        if other.text == code.text:
            return other.version
    return None


def code_object(
    reconstruction: FloatArray, code: Code, gray: npt.NDArray[np.uint8] | None = None
) -> tuple[list[FloatArray], FitObject] | None:
    """The decoded code as objects to fit, in the reconstruction's orientation, and how they
    were made: ``"modules"``, its module grid located in the reconstruction
    (pipeline.qrgrid), drawn with area integration, with the derivative of that drawing with
    respect to the grid's scale about its centre; ``"pixels"``, where no grid is found, the
    reconstruction's pixels thresholded (:func:`pixel_object`) and no derivative. ``None``
    without corners or area."""
    made = _code_object(reconstruction, code, gray)
    return None if made is None else (made[0], made[1])


def _code_object(
    reconstruction: FloatArray, code: Code, gray: npt.NDArray[np.uint8] | None = None
) -> tuple[list[FloatArray], FitObject, int] | None:
    """:func:`code_object`, and the number of module cells the object has (the located
    grid's, quiet zone included; for thresholded pixels, the fewest any symbol has,
    :data:`MIN_CELLS`)."""
    grid = locate(reconstruction, code.corners, version=_version(reconstruction, code, gray))
    if grid is not None:
        h = SCALE_STEP
        shape = reconstruction.shape
        grids = [grid, grid.scaled(1.0 + h), grid.scaled(1.0 - h)]
        drawn, wider, narrower = map_split(lambda g: g.render(shape), grids, helper())
        return [drawn, (wider - narrower) / np.float32(2 * h)], "modules", int(grid.modules.size)
    obj = pixel_object(reconstruction, code, gray=gray)
    return None if obj is None else ([obj], "pixels", MIN_CELLS)


def pixel_object(
    reconstruction: FloatArray,
    code: Code,
    *,
    expand: float = QUIET_ZONE_EXPAND,
    gray: npt.NDArray[np.uint8] | None = None,
) -> FloatArray | None:
    """The reconstruction inside the decoder's corners widened by ``expand`` (to take in the
    quiet zone) binarised by Otsu's threshold (1 bright, 0 dark), dark outside; ``None``
    without corners or area."""
    if len(code.corners) < 3:
        return None
    corners = np.asarray(code.corners, dtype=np.float64)
    if not np.all(np.isfinite(corners)):
        return None
    centre = corners.mean(axis=0)
    quad = np.rint(centre + (corners - centre) * expand).astype(np.int32)
    mask = np.zeros(reconstruction.shape, np.uint8)
    cv2.fillPoly(mask, [quad], 1)
    inside = mask > 0
    if np.count_nonzero(inside) < MIN_CODE_PIXELS:
        return None
    if gray is None:
        gray = to_gray8(np.asarray(reconstruction))
    threshold, _ = cv2.threshold(gray[inside].reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return ((gray > threshold) & inside).astype(np.float32)


def _best_fit(gram: FloatArray, y: FloatArray, b_norm2: float) -> tuple[float, float]:
    """Largest normalised correlation of ``b`` with ``m0 + a m1`` (``|a| <= MAX_SCALE_CHANGE``;
    just ``m0`` when there is one model), and that ``a``, from the models' Gram matrix and
    their products with ``b`` (``y``): the least-squares projection of ``b`` on the models'
    span, or the bound where the free optimum lies beyond it."""
    if gram.shape[0] == 1:
        den = float(gram[0, 0])
        return ((float(y[0]) ** 2 / (den * b_norm2)) if den > 0 else 0.0), 0.0
    try:
        coef = np.linalg.solve(gram, y)
    except np.linalg.LinAlgError:
        coef = np.array([0.0, 0.0])
    a = float(coef[1] / coef[0]) if coef[0] != 0 else math.inf
    if abs(a) <= MAX_SCALE_CHANGE and math.isfinite(float(coef @ y)):
        return float(coef @ y) / b_norm2, a
    a = math.copysign(MAX_SCALE_CHANGE, a) if math.isfinite(a) else 0.0
    num = float(y[0] + a * y[1])
    den = float(gram[0, 0] + 2.0 * a * gram[0, 1] + a * a * gram[1, 1])
    return ((num**2 / (den * b_norm2)) if den > 0 else 0.0), a


#: A fit that ends on a bound of its span starts again, centred on that bound, at most this
#: many times (see :func:`refine_distance`).
MAX_EXTENSIONS = 2


@dataclasses.dataclass(frozen=True)
class _Search:
    """One bounded search of the fit over ``[s_lo, s_hi]``: where it ended, the squared
    normalised correlation there, the fitted scale, whether it ended inside the span, the
    model evaluations it took, and the objective it maximised (the squared normalised
    correlation as a function of ``s``, from the interpolated Gram matrix)."""

    s: float
    value: float
    scale: float
    interior: bool
    evaluations: int
    objective: Callable[[float], float]

    def curvature(self, step: float) -> float:
        """``-d^2 value / ds^2`` at the search's end, a central difference of ``step``."""
        return (2.0 * self.value - self.objective(self.s + step) - self.objective(self.s - step)) / (
            step * step
        )


def _search(
    fit: ShadowFit,
    *,
    b_norm2: float,
    centre_mm: float,
    span: float,
    tolerance: float,
    max_evaluations: int,
) -> _Search:
    """The bounded Brent search in ``s`` within ``span`` (relative, in ``z``) of
    ``centre_mm``."""
    pool = helper()
    d = fit.d
    s0 = s_of_z(d, centre_mm)
    xatol = s_tolerance(s0, tolerance)
    s_lo, s_hi = s_of_z(d, centre_mm * (1.0 + span)), s_of_z(d, centre_mm * (1.0 - span))
    # The models' energies change slowly and smoothly across the span, their products with the
    # frame sharply; but the fit's peak is broad enough that the energies' slope moves it, so
    # the Gram matrix is interpolated (quadratic in s, from the span's ends and its centre),
    # not frozen.
    nodes = (s_lo, s0, s_hi)
    grams = fit.grams(nodes, pool)
    evaluations = len(nodes)

    def gram_at(s: float) -> FloatArray:
        out = np.zeros_like(grams[0])
        for i, (node, g) in enumerate(zip(nodes, grams, strict=True)):
            weight = 1.0
            for j, other in enumerate(nodes):
                if j != i:
                    weight *= (s - other) / (node - other)
            out += weight * g
        return out

    scales: dict[float, float] = {}

    def negative_fit(s: float) -> float:
        nonlocal evaluations
        evaluations += 1
        value, scales[s] = _best_fit(gram_at(s), fit.products(s), b_norm2)
        return -value

    opt = scipy.optimize.minimize_scalar(
        negative_fit,
        bounds=(s_lo, s_hi),
        method="bounded",
        options={"xatol": xatol, "maxiter": max_evaluations},
    )
    s_best = float(opt.x)
    interior = min(s_best - s_lo, s_hi - s_best) > 2.0 * xatol

    def objective(s: float) -> float:
        return _best_fit(gram_at(s), fit.products(s), b_norm2)[0]

    return _Search(s_best, -float(opt.fun), scales.get(s_best, 0.0), interior, evaluations, objective)


def refine_distance(
    frame: FloatArray,
    camera: CameraModel,
    *,
    reconstruction: FloatArray,
    code: Code,
    start_mm: float,
    span: float = 0.12,
    tolerance: float = 2e-4,
    max_evaluations: int = 20,
    gray: npt.NDArray[np.uint8] | None = None,
    extensions: int = MAX_EXTENSIONS,
    noise_sigma: float | None = None,
) -> Refinement | None:
    """Refine ``start_mm`` by fitting the shadow of ``code``'s pattern to ``frame``.

    ``reconstruction`` is the image the code was decoded from, in display orientation (the
    scan's, rotated by 180 degrees from the sensor); ``camera`` has the frame's pitch and
    shape; ``gray``, where the caller has it, the 8-bit image the decoders read;
    ``noise_sigma`` the frame's noise (pipeline.noise), which tells the residual's noise from
    the model's error in the fit's uncertainty (unknown: all of it counts as the model's).
    ``None`` when the code gives no object to fit.

    The search runs within ``span`` of ``start_mm``. One that ends on a bound of its span
    starts again centred on that bound, at most ``extensions`` times: the fit's objective is
    one broad peak over the distance, and at low light the focus search that gives
    ``start_mm`` can be off by more than the span, so the first search climbs that peak's
    flank to its bound; the peak lies beyond it. A fit still on a bound after its extensions
    is not accepted (a small noise-free code can run to any bound), nor one found beyond the
    first span whose own uncertainty (:meth:`ShadowFit.uncertainty`) is as wide as a span:
    its objective is then as flat as the model's error allows (a code blurred by motion,
    whose drawn object is not the scene's, climbs such a plateau past the bound), and leaving
    the first span needs a peak resolved there. An accepted fit carries its uncertainty; a
    fit not accepted ends where it got, and carries none.
    """
    b = np.asarray(frame, dtype=np.float64)
    b = b - b.mean()
    b_norm2 = float(np.vdot(b, b))
    if not b_norm2 > 0:
        return None  # a flat frame: no shadow to fit
    # the frame's padded spectrum needs no object: on the second core while the grid is located
    pool = helper()
    padded = ShadowFit.padded_shape(b.shape)
    frame_spectrum = pool.submit(padded_spectrum, b, padded) if pool is not None else None
    made = _code_object(reconstruction, code, gray)
    if made is None:
        return None
    objects, kind, cells = made
    fit = ShadowFit(
        b, camera, objects, frame_spectrum=None if frame_spectrum is None else frame_spectrum.result()
    )
    d = camera.mask_distance_mm

    def search(centre_mm: float) -> _Search:
        return _search(
            fit,
            b_norm2=b_norm2,
            centre_mm=centre_mm,
            span=span,
            tolerance=tolerance,
            max_evaluations=max_evaluations,
        )

    first = best = search(start_mm)
    evaluations = best.evaluations
    for _ in range(max(0, extensions)):
        if best.interior or not (math.isfinite(best.value) and best.value > 0):
            break
        again = search(z_of_s(d, best.s))
        evaluations += again.evaluations
        if not again.value > best.value:
            break  # no better beyond the bound: the bound was a wall, not a flank
        best = again
    if not (math.isfinite(best.value) and best.value > 0):
        return None
    z = z_of_s(d, best.s)
    accepted = best.interior
    uncertainty = None
    if accepted:
        parts = fit.uncertainty(
            best.s,
            best.scale,
            step=s_tolerance(best.s, UNCERTAINTY_STEP),
            curvature=best.curvature(s_tolerance(best.s, PROFILE_STEP)),
            cells=cells,
            noise_sigma=noise_sigma,
        )
        if parts is None:
            # no curvature to read: the fit knows the distance no better than its span
            uncertainty = span * z
        else:
            # sigma_z from sigma_s (pipeline.depth: dz/z = ds/s sqrt(s) / (2 (sqrt(s) - 1))),
            # with the search's own tolerance beside it
            root = math.sqrt(best.s)
            z_sigma = z * parts.total / best.s * root / (2.0 * (root - 1.0))
            uncertainty = math.hypot(z_sigma, tolerance * z)
            if not math.isfinite(uncertainty):
                uncertainty = None
        if best is not first and not (uncertainty is not None and uncertainty < span * z):
            accepted, uncertainty = False, None  # beyond the span, it resolved no peak
    return Refinement(
        z, start_mm, evaluations, math.sqrt(best.value), accepted, kind, best.scale, uncertainty
    )


#: How far the focus search's distance is trusted where it is the result's: a conservative
#: relative standard uncertainty. The sharpness metrics peak a few per cent off the true
#: distance on noise-free frames (the module docstring), and further where noise dominates
#: the fringes (below :data:`pipeline.autofocus.LOW_LIGHT_FOCUS_DB`), where the
#: larger bound applies; a curve with other peaks of about the found one's height, or a fit
#: that ran far from the focus and was not accepted, widens it (:func:`focus_uncertainty_mm`).
FOCUS_UNCERTAINTY = 0.05
LOW_LIGHT_FOCUS_UNCERTAINTY = 0.10


def focus_uncertainty_mm(
    distance_mm: float,
    *,
    snr_db: float,
    peaks_mm: Sequence[float] = (),
    rejected: Refinement | None = None,
) -> float | None:
    """A conservative standard uncertainty (mm) of a distance found by the focus search: the
    relative bound of :data:`FOCUS_UNCERTAINTY` (:data:`LOW_LIGHT_FOCUS_UNCERTAINTY` below
    :data:`pipeline.autofocus.LOW_LIGHT_FOCUS_DB`, and where the SNR is unknown), at least
    as wide as the distance to any of the focus curve's other comparable peaks
    (``peaks_mm``: the search could as well have settled there) and to where a shadow fit
    that was not accepted ended (``rejected``: the fit's objective still rose there, so the
    frame's shadow matches better at least that far away). ``None`` for a distance that is
    not finite and positive."""
    if not (math.isfinite(distance_mm) and distance_mm > 0):
        return None
    low_light = not (math.isfinite(snr_db) and snr_db >= LOW_LIGHT_FOCUS_DB)
    sigma = (LOW_LIGHT_FOCUS_UNCERTAINTY if low_light else FOCUS_UNCERTAINTY) * distance_mm
    for z in peaks_mm:
        if math.isfinite(z):
            sigma = max(sigma, abs(z - distance_mm))
    if rejected is not None and not rejected.accepted and math.isfinite(rejected.distance_mm):
        sigma = max(sigma, abs(rejected.distance_mm - distance_mm))
    return sigma


def distance_uncertainty_mm(
    distance_mm: float,
    *,
    refinement: Refinement | None,
    snr_db: float,
    peaks_mm: Sequence[float] = (),
) -> float | None:
    """The standard uncertainty (mm) of a result's ``distance_mm``: the shadow fit's own
    where the distance is the accepted fit's, the focus search's conservative bound
    (:func:`focus_uncertainty_mm`) where it is the focus search's (an accepted fit whose
    uncertainty is not defined counts as none). ``None`` only for a distance that is not
    finite and positive; never NaN."""
    if refinement is not None and refinement.accepted and refinement.uncertainty_mm is not None:
        if math.isfinite(refinement.uncertainty_mm) and refinement.distance_mm == distance_mm:
            return refinement.uncertainty_mm
    return focus_uncertainty_mm(distance_mm, snr_db=snr_db, peaks_mm=peaks_mm, rejected=refinement)


def padded_spectrum(image: FloatArray, padded: tuple[int, int]) -> ComplexArray:
    """The half spectrum of ``image`` (float32) centred on a zero ``padded`` canvas, where
    :class:`ShadowFit` places the frame and its objects. The canvas's zero rows transform to
    zero: the transform along the rows runs over the image's rows that are not zero (an
    object's are fewer than the frame's), then along the columns in full."""
    rows, cols = image.shape
    out = np.zeros((padded[0], padded[1] // 2 + 1), dtype=np.complex64)
    nonzero = np.flatnonzero(np.any(image != 0, axis=1))
    if nonzero.size == 0:
        return out
    first, last = int(nonzero[0]), int(nonzero[-1]) + 1
    band = np.zeros((last - first, padded[1]), dtype=np.float32)
    band[:, cols // 2 : cols // 2 + cols] = image[first:last]
    out[rows // 2 + first : rows // 2 + last] = rfft(band, axis=1)
    return fft(out, axis=0, overwrite=True)


def _inner_products(vectors: FloatArray) -> FloatArray:
    """``vectors @ vectors.T`` for a few long rows, one dot product per pair: BLAS's matrix
    product of so flat a matrix is several times slower than its dot products."""
    count = len(vectors)
    out = np.empty((count, count))
    for i in range(count):
        for j in range(i, count):
            out[i, j] = out[j, i] = np.dot(vectors[i], vectors[j])
    return out


def _re_outer(cy: ComplexArray, *cx: ComplexArray) -> FloatArray:
    """``Re(sum_i cy_i cx_i^T)`` in float32 as one real matrix product: ``cy`` holds the
    column factors ``cy_i`` one after another (each of the rows' length), ``cx`` the row
    factors, one for each."""
    rows = len(cy) // len(cx)
    u = np.empty((rows, 2 * len(cx)), dtype=np.float32)
    w = np.empty((2 * len(cx), len(cx[0])), dtype=np.float32)
    for i, x in enumerate(cx):
        part = cy[i * rows : (i + 1) * rows]
        u[:, 2 * i], u[:, 2 * i + 1] = part.real, -part.imag
        w[2 * i], w[2 * i + 1] = x.real, x.imag
    out: FloatArray = u @ w
    return out


class ShadowFit:
    """The shadow models of a code's objects for a frame, as functions of ``s = (1 + d/z)^2``:
    the model of object ``k`` is ``m_k(s) = crop(T_s * pad(o_k)) - mean`` on a grid padded to
    (at least) twice the frame, so the shadow is cut at the sensor's edge as the real one is.

    :meth:`products` gives ``<b, m_k(s)>`` without an inverse transform: with the frame on the
    padded grid, ``<b, crop(y)> = <pad(b), y>``, which Parseval turns into a sum over the half
    spectrum of ``Re(conj(B) O_k) G_s``, and ``G_s`` factors into two 1-D chirp spectra
    (:func:`pipeline.optics.transfer_factors`), so the sum is two matrix-vector products
    (``b`` is zero-mean, so the models' means drop out); the transfer function is even in
    the row frequency, so the frame's and an object's cross spectrum is summed with its
    mirror rows once and each product reads half of it. :meth:`grams` gives ``<m_j, m_k>``,
    which needs the models themselves (an inverse transform each, three quarters of a full
    one: the frame's rows only)."""

    def __init__(
        self,
        b: FloatArray,
        camera: CameraModel,
        objects: list[FloatArray],
        *,
        frame_spectrum: ComplexArray | None = None,
    ) -> None:
        """``frame_spectrum``, where the caller has it, is ``padded_spectrum(b, padded)``."""
        rows, cols = b.shape
        self.padded = self.padded_shape(b.shape)
        self.rows, self.cols = rows, cols
        self.r0, self.c0 = rows // 2, cols // 2
        self.camera = camera.with_shape(self.padded)
        self.d = camera.mask_distance_mm
        self.b = b.ravel()
        # the objects in sensor orientation
        todo = [np.rot90(obj, 2) for obj in objects]
        if frame_spectrum is None:
            todo.append(b)
        spectra = map_split(lambda image: padded_spectrum(image, self.padded), todo, helper())
        self.spectra = spectra[: len(objects)]
        if frame_spectrum is None:
            frame_spectrum = spectra[-1]
        # the half spectrum's columns stand for themselves and their mirror images, but for
        # the zero frequency and (even widths) the Nyquist column
        weights = np.full(self.padded[1] // 2 + 1, 2.0)
        weights[0] = 1.0
        if self.padded[1] % 2 == 0:
            weights[-1] = 1.0
        weights /= self.padded[0] * self.padded[1]
        cross = np.empty((len(self.spectra), *self.spectra[0].shape), dtype=np.float32)
        for k, spectrum in enumerate(self.spectra):
            kernels.cross_spectrum(frame_spectrum, spectrum, weights.astype(np.float32), cross[k])
        # the transfer function is even in the row frequency (the chirp spectrum cy and the
        # band's contrast both are): a row and its mirror image are summed once here, and
        # every product reads half the rows
        rows_padded = self.padded[0]
        self.cross = cross[:, : rows_padded // 2 + 1].copy()
        self.cross[:, 1 : (rows_padded + 1) // 2] += cross[:, rows_padded - 1 : rows_padded // 2 : -1]
        self._product = np.empty_like(self.spectra[0])

    @staticmethod
    def padded_shape(shape: tuple[int, ...]) -> tuple[int, int]:
        """At least twice the frame, of a size the FFT factors well: the DFM's binned 409 x 614
        would pad to 818 x 1228 (primes 409 and 307), whose inverse FFT is several times slower
        than that of 864 x 1250."""
        return (
            scipy.fft.next_fast_len(2 * int(shape[0]), real=True),
            scipy.fft.next_fast_len(2 * int(shape[1]), real=True),
        )

    def _distance(self, s: float) -> float:
        return z_of_s(self.d, s)

    def products(self, s: float) -> FloatArray:
        """``<b, m_k(s)>`` for every object ``k``."""
        f = transfer_factors(self.camera, self._distance(s), self.padded)
        half = len(self.cross[0])
        cross = self.cross if f.contrast is None else self.cross * f.contrast[:half]
        cy = f.cy[:half]
        # sum(A * 1/2 Re(cy cx)) = 1/2 (Re cy . A Re cx - Im cy . A Im cx), summed in float64
        along = cross @ np.stack([f.cx.real, f.cx.imag], axis=1).astype(np.float32)  # (k, rows, 2)
        out: FloatArray = 0.5 * (
            along[..., 0].astype(np.float64) @ cy.real - along[..., 1].astype(np.float64) @ cy.imag
        )
        return out

    def _shadow(
        self, spectrum: ComplexArray, g: FloatArray, *, product: ComplexArray, out: FloatArray
    ) -> None:
        """``out`` (float64, the frame's pixels in a row) = ``crop(irfft2(spectrum g))`` less
        its mean; ``product`` is scratch of the spectrum's shape."""
        rows, cols, r0, c0 = self.rows, self.cols, self.r0, self.c0
        # crop(irfft2(spectrum g)): the inverse along the columns in full, then along the rows
        # only for the frame's rows (three quarters of a full inverse transform)
        np.multiply(spectrum, g, out=product)
        half = ifft(product, axis=0, overwrite=True)[r0 : r0 + rows]
        m = irfft(half, n=self.padded[1], axis=1)[:, c0 : c0 + cols]
        np.subtract(m, m.mean(dtype=np.float64), out=out.reshape(rows, cols))

    def _transfer(self, s: float) -> FloatArray:
        """The fringe transfer function at ``s`` on the padded grid (float32), that of
        :func:`pipeline.optics.transfer_function` without its constant: ``1/2 Re(cy cx)`` as
        one rank-2 matrix product of its factors, times the band's contrast where there is
        one."""
        f = transfer_factors(self.camera, self._distance(s), self.padded)
        g = _re_outer(0.5 * f.cy, f.cx)
        if f.contrast is not None:
            g *= f.contrast
        return g

    def _transfer_pair(self, s: float, step: float) -> tuple[FloatArray, FloatArray]:
        """The mean of the transfer functions at ``s + step`` and ``s - step`` and their
        central difference, ``(G+ - G-) / (2 step)`` (float32). Without a band the
        difference is taken in the factors, ``cy+ cx+ - cy- cx- = (cy+ - cy-) cx+ +
        cy- (cx+ - cx-)``, in float64, so that the small step cancels nothing in float32."""
        upper = transfer_factors(self.camera, self._distance(s + step), self.padded)
        lower = transfer_factors(self.camera, self._distance(s - step), self.padded)
        if upper.contrast is None or lower.contrast is None:
            mean = _re_outer(np.concatenate([upper.cy, lower.cy]) * 0.25, upper.cx, lower.cx)
            slope = _re_outer(
                np.concatenate([upper.cy - lower.cy, lower.cy]) * (0.25 / step), upper.cx, upper.cx - lower.cx
            )
            return mean, slope
        g_up = _re_outer(0.5 * upper.cy, upper.cx) * upper.contrast
        g_lo = _re_outer(0.5 * lower.cy, lower.cx) * lower.contrast
        return 0.5 * (g_up + g_lo), (g_up - g_lo) * np.float32(1.0 / (2.0 * step))

    def models(self, s: float) -> FloatArray:
        """The models ``m_k(s)``, one a row, in fresh arrays: what :meth:`products`,
        :meth:`grams` and :meth:`uncertainty` compute without them, spelt out (the fit itself
        never asks for them)."""
        g = self._transfer(s)
        product = np.empty_like(self._product)
        models = np.empty((len(self.spectra), self.rows * self.cols))
        for k, spectrum in enumerate(self.spectra):
            self._shadow(spectrum, g, product=product, out=models[k])
        return models

    def grams(self, nodes: Sequence[float], pool: concurrent.futures.Executor | None) -> list[FloatArray]:
        """The models' Gram matrix ``<m_j(s), m_k(s)>`` at each ``s`` of ``nodes``. The nodes' transfer functions, and then the
        models (one for each node and object), are independent: every second of them runs on
        ``pool``'s thread where there is one (the scan's second core), which balances two
        objects' models over two cores better than whole nodes do."""
        transfers = map_split(self._transfer, nodes, pool)
        count = len(self.spectra)
        models = np.empty((len(nodes), count, self.rows * self.cols))

        def model(task: tuple[int, int]) -> None:
            i, k = task
            product = self._product if pool is None else np.empty_like(self._product)
            self._shadow(self.spectra[k], transfers[i], product=product, out=models[i, k])

        map_split(model, [(i, k) for i in range(len(nodes)) for k in range(count)], pool)
        return [_inner_products(m) for m in models]

    def uncertainty(
        self,
        s: float,
        scale: float,
        *,
        step: float,
        curvature: float,
        cells: int,
        noise_sigma: float | None,
    ) -> FitUncertainty | None:
        """The standard uncertainty of the fitted ``s``, in three parts (``None`` where it is
        not defined): the noise's, the scale's and the model's.

        **Noise.** The fitted shadow is ``M = alpha (m_0 + a m_1)``; about the optimum the
        frame is ``b = M + dM/ds ds + r``, and least squares in ``(s, alpha, a)`` gives
        ``ds = <r, g> / ||g||^2`` with ``g`` the part of ``dM/ds`` outside the span of the
        models (``m_0`` and ``m_1``, or ``m_0 + a m_1`` alone where ``a`` sits on its bound
        and is not free): what distance and scale share is not counted as knowledge of the
        distance, and its variance is ``g' C g / H^2``. ``H`` is the curvature of half the
        profiled least-squares objective, ``||b||^2 (1 - c(s)^2) / 2`` with ``c`` the
        normalised correlation the search maximised (``curvature``: ``-d^2 c^2 / ds^2`` there,
        from the search's own objective): ``||g||^2`` where the model explains the frame up
        to noise (Gauss-Newton), but smaller where it leaves much unexplained, whose own
        curvature then flattens the objective, and the flat objective is the honest one.
        ``C``, the residual's covariance, is taken as stationary with the residual's own power
        spectrum smoothed over :data:`SPECTRUM_SMOOTHING` bins a side (a periodogram alone is
        too noisy): ``g' C g = sum_k S_k |G_k|^2 / N^2``. White noise of variance
        ``sigma^2`` and a model that explains the rest give back ``sigma^2 / ||g||^2``.

        **Model.** What the residual holds beyond the frame's noise (``||r||^2 - N
        noise_sigma^2``; all of it where the noise is unknown) is the model's error: the drawn
        object is not the scene's (a blurred or mis-drawn module, the display's pixels) nor
        the camera model the optics. Such an error is no sum of ``N`` independent pixel
        errors, which is what the noise part takes it for and what makes that part shrink
        with the frame's size: it is made in the object, so it is counted as ``cells``
        independent errors, one per module cell of the drawn symbol, each of the error's
        mean energy. Their projection on ``g`` has the variance
        ``(||r||^2 - N noise_sigma^2) / cells ||g||^2 / H^2``: a frame the model leaves
        largely unexplained at high SNR is limited by that, not by its noise.

        **Scale.** Distance and scale trade against each other along a valley of the
        objective, ``ds/da = -<g_s, g_a> / ||g_s||^2`` (``g_s``, ``g_a`` the model's slopes in
        ``s`` and ``a`` outside the shadow itself). The fitted ``a`` is how far the grid
        located in the reconstruction was off in scale; what of that error the linear scale
        term does not capture (the grid's own distortion) moves the distance along the
        valley, by up to ``|ds/da| |a|``.

        ``dM/ds`` is a central difference of ``step``.
        """
        hessian = 0.5 * float(self.b @ self.b) * curvature
        if not (math.isfinite(s) and math.isfinite(scale) and step > 0 and cells > 0):
            return None
        if not (math.isfinite(hessian) and hessian > 0):
            return None  # no peak at this scale: the objective is flat or falls nowhere
        two = len(self.spectra) > 1
        a = scale if two else 0.0
        # The shadow m_0 + a m_1 at s (the mean of its models at s +- step), its slope in s
        # (their central difference) and, with two objects, m_1 at s: the transforms are
        # linear, so the objects and the two distances are combined in the spectrum and three
        # inverse transforms (two with one object) give all of them. m_0 = shape - a m_1.
        mean_g, slope_g = self._transfer_pair(s, step)
        combined = self.spectra[0] + np.float32(a) * self.spectra[1] if two else self.spectra[0]
        # the vectors, and the frame after them for their products with it
        stacked = np.empty((4 if two else 3, self.rows * self.cols))
        stacked[-1] = self.b
        vectors = stacked[:-1]
        self._shadow(combined, mean_g, product=self._product, out=vectors[0])
        self._shadow(combined, slope_g, product=self._product, out=vectors[1])
        if two:
            self._shadow(self.spectra[1], mean_g, product=self._product, out=vectors[2])
        # every product of shape (row 0), slope (row 1), m_1 (row 2) and the frame
        everything = _inner_products(stacked)
        products, with_b = everything[:-1, :-1], everything[:-1, -1]
        shape_norm2 = float(products[0, 0])
        if not (math.isfinite(shape_norm2) and shape_norm2 > 0):
            return None
        alpha = float(with_b[0]) / shape_norm2
        free = two and abs(a) < MAX_SCALE_CHANGE
        # the basis in the vectors: m_0 and m_1 where the scale is free, the shape alone if not
        to_basis = np.array([[1.0, 0.0, -a], [0.0, 0.0, 1.0]]) if free else np.eye(1, len(vectors))
        gram = to_basis @ products @ to_basis.T
        try:
            coef = np.linalg.solve(gram, to_basis @ with_b)
            along = np.linalg.solve(gram, to_basis @ products[:, 1])
        except np.linalg.LinAlgError:
            return None
        residual = self.b - (coef @ to_basis) @ vectors
        # the fitted shadow's amplitude scales its slopes
        g = alpha * ((np.eye(1, len(vectors), 1)[0] - along @ to_basis) @ vectors)
        g_norm2 = float(g @ g)
        if not (math.isfinite(g_norm2) and g_norm2 > 0 and np.all(np.isfinite(residual))):
            return None
        shape2 = (self.rows, self.cols)
        power = np.abs(rfft2(residual.reshape(shape2).astype(np.float32))).astype(np.float64) ** 2
        size = (min(SPECTRUM_SMOOTHING, power.shape[0]), min(SPECTRUM_SMOOTHING, power.shape[1]))
        # the half spectrum's rows wrap around (negative frequencies); its columns do not
        power = scipy.ndimage.uniform_filter(power, size=size, mode=("wrap", "reflect"))
        # the half spectrum's columns stand for themselves and their mirror images, but for
        # the zero frequency and (even widths) the Nyquist column
        weights = np.full(power.shape[1], 2.0)
        weights[0] = 1.0
        if self.cols % 2 == 0:
            weights[-1] = 1.0
        spectrum = np.abs(rfft2(g.reshape(shape2).astype(np.float32))).astype(np.float64) ** 2
        n = float(self.rows * self.cols)
        noise = float(np.sum(power * spectrum * weights)) / (n * n) / (hessian * hessian)
        residual_norm2 = float(residual @ residual)
        floor = (
            n * noise_sigma * noise_sigma if noise_sigma is not None and math.isfinite(noise_sigma) else 0.0
        )
        model = max(residual_norm2 - floor, 0.0) / cells * g_norm2 / (hessian * hessian)
        valley = 0.0
        if two and a != 0.0:
            # both slopes outside the shadow itself (its amplitude is free), g_s = alpha (slope
            # - <shape, slope> shape / ||shape||^2) and g_a likewise of m_1, from their products
            g_s_norm2 = alpha * alpha * float(products[1, 1] - products[0, 1] ** 2 / shape_norm2)
            g_s_a = alpha * alpha * float(products[1, 2] - products[0, 1] * products[0, 2] / shape_norm2)
            if g_s_norm2 > 0:
                valley = abs(g_s_a / g_s_norm2 * a)
        parts = FitUncertainty(math.sqrt(max(noise, 0.0)), valley, math.sqrt(model))
        return parts if all(math.isfinite(v) for v in dataclasses.astuple(parts)) else None
