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
about its centre. The scale is fitted because the frame barely tells it from the distance: a
grid drawn 0.37 % too large (half a pixel at each corner of a 250 px code, what the alignment
on a reconstruction 1 % out of focus gave) moved the fitted distance by 5 %; linearised, the
best ``a`` for each z is a 2 x 2 least-squares solve (bounded by :data:`MAX_SCALE_CHANGE`).
The convolution is linear, on a grid padded to (at least) twice the frame and cropped back, because the
real shadow of an off-centre point is cut by the sensor's edge and not wrapped around it as
the circular model of ADMM assumes: that cut is one of the biases of the metrics. The search
is a bounded Brent in ``s = (1 + d/z)^2`` within ``span`` (12 %) of the focus search's
distance. Where no grid is found (a symbol too small, corners off), the reconstruction's
pixels thresholded inside the widened corners stand in, without the scale term.

Measured on bench.realistic's frames (binary mask, 440-700 nm, monitor pixels, ambient light,
true d, 54 frames, QR v1-6 at 150-350 mm in 25 mm steps): mean distance error from the focus
search's 1.98 % to 0.44 % at 25 dB and from 2.41 % to 0.46 % with shot noise at 2e5 photons
(max 1.7 and 2.0 %). With shot noise, thresholded pixels as the object gave 1.40 % (within
5 %), the aligned grid without its scale 0.79 %; at 25 dB the grid without its scale 0.86 %
and the simulator's own object 0.39 %. On the paper's ideal frames (Gabor mask, no band,
25 dB; 216 of bench.core's) the fit takes the focus search's 1.06 % mean error to 0.21 %
(max 4.5 -> 2.5 %), so every scan refines by default; about 80 ms a decoded frame. With the
true object the fit's own floor on binary-mask frames (up to 1.7 %, noise-free) is the mask's
3rd and 5th harmonics, which the camera's transfer function leaves out; putting them in the fit
lowered that floor to 0.1 % but not the scan's mean with the located grid (0.44 -> 0.43 %), so
they are left out.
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

from .decode import Code, decode_zxing, to_gray8, zxing_available
from .depth import s_of_z, s_tolerance, z_of_s
from .operators import ifft, irfft, rfft2
from .optics import CameraModel, transfer_function
from .qrgrid import locate

FloatArray = npt.NDArray[np.floating[Any]]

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
    optimum (measured: a small noise-free code at 310 mm ran to +5 %) and is not used."""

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


def _version(reconstruction: FloatArray, code: Code) -> int | None:
    """The code's QR version: the decoder's, or zxing-cpp's reading of the same image (a
    fraction of a millisecond, against resampling the image for every candidate version)."""
    if code.version is not None or not zxing_available():
        return code.version
    for other in decode_zxing(to_gray8(reconstruction)):
        if other.text == code.text:
            return other.version
    return None


def code_object(reconstruction: FloatArray, code: Code) -> tuple[list[FloatArray], FitObject] | None:
    """The decoded code as objects to fit, in the reconstruction's orientation, and how they
    were made: ``"modules"``, its module grid located in the reconstruction
    (pipeline.qrgrid), drawn with area integration, with the derivative of that drawing with
    respect to the grid's scale about its centre; ``"pixels"``, where no grid is found, the
    reconstruction's pixels thresholded (:func:`pixel_object`) and no derivative. ``None``
    without corners or area."""
    grid = locate(reconstruction, code.corners, version=_version(reconstruction, code))
    if grid is not None:
        h = SCALE_STEP
        shape = reconstruction.shape
        drawn = grid.render(shape)
        slope = (grid.scaled(1.0 + h).render(shape) - grid.scaled(1.0 - h).render(shape)) / np.float32(2 * h)
        return [drawn, slope], "modules"
    obj = pixel_object(reconstruction, code)
    return None if obj is None else ([obj], "pixels")


def pixel_object(
    reconstruction: FloatArray, code: Code, expand: float = QUIET_ZONE_EXPAND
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
    gray = to_gray8(np.asarray(reconstruction))
    threshold, _ = cv2.threshold(gray[inside].reshape(-1, 1), 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return ((gray > threshold) & inside).astype(np.float32)


def _best_fit(models: FloatArray, b: FloatArray, b_norm2: float) -> tuple[float, float]:
    """Largest normalised correlation of ``b`` with ``m0 + a m1`` (``|a| <= MAX_SCALE_CHANGE``;
    just ``m0`` when ``models`` has one row), and that ``a``: the least-squares projection of
    ``b`` on the models' span, or the bound where the free optimum lies beyond it."""
    m0 = models[0]
    if models.shape[0] == 1:
        den = float(m0 @ m0)
        return ((float(b @ m0) ** 2 / (den * b_norm2)) if den > 0 else 0.0), 0.0
    gram = models @ models.T
    y = models @ b
    try:
        coef = np.linalg.solve(gram, y)
    except np.linalg.LinAlgError:
        coef = np.array([0.0, 0.0])
    a = float(coef[1] / coef[0]) if coef[0] != 0 else math.inf
    if abs(a) <= MAX_SCALE_CHANGE and math.isfinite(float(coef @ y)):
        return float(coef @ y) / b_norm2, a
    a = math.copysign(MAX_SCALE_CHANGE, a) if math.isfinite(a) else 0.0
    m = m0 + a * models[1]
    den = float(m @ m)
    return ((float(b @ m) ** 2 / (den * b_norm2)) if den > 0 else 0.0), a


def refine_distance(
    frame: FloatArray,
    camera: CameraModel,
    reconstruction: FloatArray,
    code: Code,
    start_mm: float,
    span: float = 0.12,
    tolerance: float = 2e-4,
    max_evaluations: int = 20,
) -> Refinement | None:
    """Refine ``start_mm`` by fitting the shadow of ``code``'s pattern to ``frame``.

    ``reconstruction`` is the image the code was decoded from, in display orientation (the
    scan's, rotated by 180 degrees from the sensor); ``camera`` has the frame's pitch and
    shape. ``None`` when the code gives no object to fit.
    """
    made = code_object(reconstruction, code)
    if made is None:
        return None
    objects, kind = made
    rows, cols = frame.shape
    # at least twice the frame, of a size the FFT factors well: the DFM's binned 409 x 614
    # would pad to 818 x 1228 (primes 409 and 307), an inverse FFT 4.5x slower than 864 x 1250
    padded = (scipy.fft.next_fast_len(2 * rows, real=True), scipy.fft.next_fast_len(2 * cols, real=True))
    r0, c0 = rows // 2, cols // 2
    spectra = []
    for obj in objects:
        canvas = np.zeros(padded, dtype=np.float32)
        canvas[r0 : r0 + rows, c0 : c0 + cols] = np.rot90(obj, 2)  # back to the sensor's orientation
        spectra.append(rfft2(canvas))
    wide = camera.with_shape(padded)
    b = np.asarray(frame, dtype=np.float64).ravel()
    b = b - b.mean()
    b_norm2 = float(b @ b)
    if not b_norm2 > 0:
        return None  # a flat frame: no shadow to fit
    d = camera.mask_distance_mm
    evaluations = 0
    scales: dict[float, float] = {}

    product = np.empty_like(spectra[0])
    models = np.empty((len(spectra), rows * cols))

    def model(spectrum: Any, g: Any) -> FloatArray:
        """crop(irfft2(spectrum g)): the inverse along the columns in full, then along the
        rows only for the frame's rows (three quarters of a full inverse transform)."""
        np.multiply(spectrum, g, out=product)
        half = ifft(product, axis=0, overwrite=True)[r0 : r0 + rows]
        return irfft(half, n=padded[1], axis=1)[:, c0 : c0 + cols]

    def negative_fit(s: float) -> float:
        nonlocal evaluations
        evaluations += 1
        z = z_of_s(d, s)
        g = transfer_function(wide, z, padded, dtype=np.float32, include_dc=False)
        for k, spectrum in enumerate(spectra):
            m = models[k]
            m[:] = model(spectrum, g).ravel()
            m -= m.mean()
        fit, scales[s] = _best_fit(models, b, b_norm2)
        return -fit

    xatol = s_tolerance(s_of_z(d, start_mm), tolerance)
    s_lo, s_hi = s_of_z(d, start_mm * (1.0 + span)), s_of_z(d, start_mm * (1.0 - span))
    opt = scipy.optimize.minimize_scalar(
        negative_fit,
        bounds=(s_lo, s_hi),
        method="bounded",
        options={"xatol": xatol, "maxiter": max_evaluations},
    )
    fit = -float(opt.fun)
    if not (math.isfinite(fit) and fit > 0):
        return None
    interior = min(float(opt.x) - s_lo, s_hi - float(opt.x)) > 2.0 * xatol
    return Refinement(
        z_of_s(d, float(opt.x)),
        start_mm,
        evaluations,
        math.sqrt(fit),
        interior,
        kind,
        scales.get(float(opt.x), 0.0),
    )
