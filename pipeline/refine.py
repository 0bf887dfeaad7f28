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

import dataclasses
import math
from typing import Any, Literal

import cv2
import numpy as np
import numpy.typing as npt
import scipy.fft
import scipy.optimize

from . import kernels
from .cores import helper, map_split
from .decode import Code, decode_zxing, to_gray8, zxing_available
from .depth import s_of_z, s_tolerance, z_of_s
from .operators import ifft, irfft, rfft2
from .optics import CameraModel, transfer_factors, transfer_function
from .qrgrid import locate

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
    grid = locate(reconstruction, code.corners, version=_version(reconstruction, code, gray))
    if grid is not None:
        h = SCALE_STEP
        shape = reconstruction.shape
        grids = [grid, grid.scaled(1.0 + h), grid.scaled(1.0 - h)]
        drawn, wider, narrower = map_split(lambda g: g.render(shape), grids, helper())
        return [drawn, (wider - narrower) / np.float32(2 * h)], "modules"
    obj = pixel_object(reconstruction, code, gray=gray)
    return None if obj is None else ([obj], "pixels")


def pixel_object(
    reconstruction: FloatArray,
    code: Code,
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


def refine_distance(
    frame: FloatArray,
    camera: CameraModel,
    reconstruction: FloatArray,
    code: Code,
    start_mm: float,
    span: float = 0.12,
    tolerance: float = 2e-4,
    max_evaluations: int = 20,
    gray: npt.NDArray[np.uint8] | None = None,
) -> Refinement | None:
    """Refine ``start_mm`` by fitting the shadow of ``code``'s pattern to ``frame``.

    ``reconstruction`` is the image the code was decoded from, in display orientation (the
    scan's, rotated by 180 degrees from the sensor); ``camera`` has the frame's pitch and
    shape; ``gray``, where the caller has it, the 8-bit image the decoders read. ``None`` when
    the code gives no object to fit.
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
    made = code_object(reconstruction, code, gray)
    if made is None:
        return None
    objects, kind = made
    fit = ShadowFit(b, camera, objects, None if frame_spectrum is None else frame_spectrum.result())
    d = camera.mask_distance_mm
    s0 = s_of_z(d, start_mm)
    xatol = s_tolerance(s0, tolerance)
    s_lo, s_hi = s_of_z(d, start_mm * (1.0 + span)), s_of_z(d, start_mm * (1.0 - span))
    # The models' energies change slowly and smoothly across the span, their products with the frame sharply; but the fit's peak is broad enough that
    # the energies' slope moves it, so the Gram matrix is interpolated (quadratic in s, from
    # the span's ends and its start), not frozen.
    nodes = (s_lo, s0, s_hi)
    # the nodes are independent: some on the scan's second core
    grams = map_split(lambda node: fit.gram(node, own_buffers=pool is not None), nodes, pool)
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
    value = -float(opt.fun)
    scale = scales.get(s_best, 0.0)
    if not (math.isfinite(value) and value > 0):
        return None
    interior = min(s_best - s_lo, s_hi - s_best) > 2.0 * xatol
    return Refinement(z_of_s(d, s_best), start_mm, evaluations, math.sqrt(value), interior, kind, scale)


def padded_spectrum(image: FloatArray, padded: tuple[int, int]) -> ComplexArray:
    """The half spectrum of ``image`` (float32) centred on a zero ``padded`` canvas, where
    :class:`ShadowFit` places the frame and its objects."""
    rows, cols = image.shape
    canvas = np.zeros(padded, dtype=np.float32)
    canvas[rows // 2 : rows // 2 + rows, cols // 2 : cols // 2 + cols] = image
    return rfft2(canvas)


class ShadowFit:
    """The shadow models of a code's objects for a frame, as functions of ``s = (1 + d/z)^2``:
    the model of object ``k`` is ``m_k(s) = crop(T_s * pad(o_k)) - mean`` on a grid padded to
    (at least) twice the frame, so the shadow is cut at the sensor's edge as the real one is.

    :meth:`products` gives ``<b, m_k(s)>`` without an inverse transform: with the frame on the
    padded grid, ``<b, crop(y)> = <pad(b), y>``, which Parseval turns into a sum over the half
    spectrum of ``Re(conj(B) O_k) G_s``, and ``G_s`` factors into two 1-D chirp spectra
    (:func:`pipeline.optics.transfer_factors`), so the sum is two matrix-vector products
    (``b`` is zero-mean, so the models' means drop out). :meth:`gram` gives ``<m_j, m_k>``,
    which needs the models themselves (two inverse transforms each)."""

    def __init__(
        self,
        b: FloatArray,
        camera: CameraModel,
        objects: list[FloatArray],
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
        self.cross = np.empty((len(self.spectra), *self.spectra[0].shape), dtype=np.float32)
        for k, spectrum in enumerate(self.spectra):
            kernels.cross_spectrum(frame_spectrum, spectrum, weights.astype(np.float32), self.cross[k])
        self._product = np.empty_like(self.spectra[0])
        self._models = np.empty((len(self.spectra), rows * cols))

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
        cross = self.cross if f.contrast is None else self.cross * f.contrast
        # sum(A * 1/2 Re(cy cx)) = 1/2 (Re cy . A Re cx - Im cy . A Im cx), summed in float64
        along = cross @ np.stack([f.cx.real, f.cx.imag], axis=1).astype(np.float32)  # (k, rows, 2)
        out: FloatArray = 0.5 * (
            along[..., 0].astype(np.float64) @ f.cy.real - along[..., 1].astype(np.float64) @ f.cy.imag
        )
        return out

    def models(self, s: float, own_buffers: bool = False) -> FloatArray:
        """The models ``m_k(s)``, one a row (a view of a buffer the next call overwrites,
        unless ``own_buffers``: then fresh arrays, for calls on two threads at once)."""
        g = transfer_function(self.camera, self._distance(s), self.padded, dtype=np.float32, include_dc=False)
        rows, cols, r0, c0 = self.rows, self.cols, self.r0, self.c0
        product = np.empty_like(self._product) if own_buffers else self._product
        models = np.empty_like(self._models) if own_buffers else self._models
        for k, spectrum in enumerate(self.spectra):
            # crop(irfft2(spectrum g)): the inverse along the columns in full, then along the
            # rows only for the frame's rows (three quarters of a full inverse transform)
            np.multiply(spectrum, g, out=product)
            half = ifft(product, axis=0, overwrite=True)[r0 : r0 + rows]
            m = models[k]
            m[:] = irfft(half, n=self.padded[1], axis=1)[:, c0 : c0 + cols].ravel()
            m -= m.mean()
        return models

    def gram(self, s: float, own_buffers: bool = False) -> FloatArray:
        """``<m_j(s), m_k(s)>`` (``own_buffers`` as in :meth:`models`)."""
        models = self.models(s, own_buffers)
        out: FloatArray = models @ models.T
        return out
