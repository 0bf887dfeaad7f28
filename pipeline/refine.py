"""Distance refinement from a decoded code: fit the forward model of the known object.

Sharpness metrics on back-propagated planes peak a few per cent away from the true distance,
by an amount that depends on the code (its size, its layout, how its shadow is cut by the
sensor's edge) and grows with broadband diffraction; noise-free frames show it as well, and
every metric tried agrees with it. Once a code has decoded, the object is known far better
than any metric knows it: inside the decoder's corners (widened to take in the quiet zone)
the reconstruction binarised by Otsu's threshold is the code's module pattern, and outside
it the object is taken as dark. The distance is then the one whose shadow of that object
best explains the frame:

    z* = argmax_z  <b, m(z)>^2 / ||m(z)||^2,    m(z) = crop(T_z * pad(o)) - mean

with ``b`` the frame about its mean and ``T_z`` the camera's zone pattern (its diffraction
model included). The convolution is linear, on a grid padded to twice the frame and cropped
back, because the real shadow of an off-centre point is cut by the sensor's edge and not
wrapped around it as the circular model of ADMM assumes: that cut is one of the biases of
the metrics. The search is a bounded Brent in ``s = (1 + d/z)^2`` within ``span`` of the
focus search's distance.

Measured on bench.realistic's frames (binary mask, 440-700 nm, monitor pixels, ambient light,
true d, 30 frames): mean distance error 2.40 % -> 1.00 % at 25 dB and 2.19 % -> 1.35 % with
shot noise at 2e5 photons; about 46 ms (8-15 model evaluations) at 512 x 512. The fit has
an error floor of about 1 % of its own (binarisation, the object's edges): on the paper's
ideal frames (Gabor mask, no band; bench.core, 504 frames) the focus search's 0.78 % mean is
better than the fit's 1.01 %, so the scan refines by default only for cameras with a band.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
import scipy.optimize

from .decode import Code, to_gray8
from .operators import irfft2, rfft2
from .optics import CameraModel, transfer_function

FloatArray = npt.NDArray[np.floating[Any]]

#: The decoder's corners are the symbol's; the quiet zone (4 modules) lies beyond them.
QUIET_ZONE_EXPAND = 1.5
#: Smallest code region (pixels) worth fitting.
MIN_CODE_PIXELS = 64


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

    def to_dict(self) -> dict[str, Any]:
        return {
            "distance_mm": self.distance_mm,
            "start_mm": self.start_mm,
            "evaluations": self.evaluations,
            "correlation": round(self.correlation, 4),
            "accepted": self.accepted,
        }


def code_object(
    reconstruction: FloatArray, code: Code, expand: float = QUIET_ZONE_EXPAND
) -> FloatArray | None:
    """The decoded code's module pattern (1 bright, 0 dark) in the reconstruction's
    orientation, dark outside the widened corners; ``None`` without corners or area."""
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


def refine_distance(
    frame: FloatArray,
    camera: CameraModel,
    reconstruction: FloatArray,
    code: Code,
    start_mm: float,
    span: float = 0.05,
    tolerance: float = 2e-4,
    max_evaluations: int = 20,
) -> Refinement | None:
    """Refine ``start_mm`` by fitting the shadow of ``code``'s pattern to ``frame``.

    ``reconstruction`` is the image the code was decoded from, in display orientation (the
    scan's, rotated by 180 degrees from the sensor); ``camera`` has the frame's pitch and
    shape. ``None`` when the code gives no object to fit.
    """
    obj = code_object(reconstruction, code)
    if obj is None:
        return None
    obj = np.ascontiguousarray(np.rot90(obj, 2))  # back to the sensor's orientation
    rows, cols = frame.shape
    padded = (2 * rows, 2 * cols)
    r0, c0 = rows // 2, cols // 2
    canvas = np.zeros(padded, dtype=np.float32)
    canvas[r0 : r0 + rows, c0 : c0 + cols] = obj
    spectrum = rfft2(canvas)
    wide = camera.with_shape(padded)
    b = np.asarray(frame, dtype=np.float64)
    b = b - b.mean()
    b_norm2 = float(np.vdot(b, b))
    d = camera.mask_distance_mm
    evaluations = 0

    def model(z: float) -> FloatArray:
        g = transfer_function(wide, z, padded, dtype=np.float32, include_dc=False)
        m = irfft2(spectrum * g, padded)[r0 : r0 + rows, c0 : c0 + cols].astype(np.float64)
        return m - m.mean()

    def negative_fit(s: float) -> float:
        nonlocal evaluations
        evaluations += 1
        m = model(d / (math.sqrt(s) - 1.0))
        den = float(np.vdot(m, m))
        if not (den > 0 and b_norm2 > 0):
            return 0.0
        num = float(np.vdot(b, m))
        return -(num * num) / (den * b_norm2)

    def s_of(z: float) -> float:
        return (1.0 + d / z) ** 2

    s0 = s_of(start_mm)
    xatol = tolerance * 2.0 * (math.sqrt(s0) - 1.0) / math.sqrt(s0) * s0
    opt = scipy.optimize.minimize_scalar(
        negative_fit,
        bounds=(s_of(start_mm * (1.0 + span)), s_of(start_mm * (1.0 - span))),
        method="bounded",
        options={"xatol": xatol, "maxiter": max_evaluations},
    )
    fit = -float(opt.fun)
    if not (math.isfinite(fit) and fit > 0):
        return None
    s_lo, s_hi = s_of(start_mm * (1.0 + span)), s_of(start_mm * (1.0 - span))
    interior = min(float(opt.x) - s_lo, s_hi - float(opt.x)) > 2.0 * xatol
    return Refinement(d / (math.sqrt(float(opt.x)) - 1.0), start_mm, evaluations, math.sqrt(fit), interior)
