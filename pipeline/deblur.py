"""Motion blur: its estimate from a reconstruction, and TV-ADMM with the blur in the model.

A code that moves during the exposure is, on the sensor, the still object convolved with a
box along the motion (uniform motion, centred on the exposure's mean position). The frame is
then ``(O * B) * T``, and since both ``B`` and the FZA shadow ``T`` are shift-invariant, the
composed forward model is one circular convolution with the product of their transfer
functions. A centred box is even, so its transfer function is real,
``B(f) = sinc(L f . u)`` (``u`` the motion's unit vector, ``L`` its length in pixels), and
the product ``G B`` drops into the solver of :mod:`pipeline.admm` unchanged: the x-step's
denominator ``|D|^2 (eta G^2 B^2 + mu)`` stays positive off DC.

A box ``L`` long nulls the frequencies ``f . u = k / L``; at two modules the first null is
the module pattern's finest period, which no linear filter brings back. The TV prior (a QR
code is piecewise constant) fills those lines in from the rest of the spectrum, as it fills
the FZA's own zero rings, at a lower weight than the scan's (:data:`TAU_FACTOR`) and with
more iterations (:data:`ITERATIONS_FACTOR`), from the blurred reconstruction.

**Estimate** (:func:`estimate_motion`, on the blurred reconstruction, a few transforms):

- *direction*: blur weakens the gradient along the motion. The image's structure tensor
  ``J = sum grad grad^T`` has its smallest eigenvector along the motion; its anisotropy
  ``(l1 - l2) / (l1 + l2)`` is the gate (:data:`MIN_ANISOTROPY`): a still code's gradients
  are as strong along both module axes, whatever its rotation; a tilted code, two codes side
  by side or a code partly out of view are anisotropic too, but less than a code moving two
  modules (the README's Hard scenes section has the measured values);
- *length*: the derivative along the motion is ``(f(x + L/2 u) - f(x - L/2 u)) / L``, whose
  autocorrelation has its deepest minimum at a lag of ``L`` along ``u`` (Yitzhaky and
  Kopeika's method). The minimum is searched over a fan of directions about the tensor's
  (:data:`FAN_DEG`), which also refines the direction. The code's own modules give minima
  too (edges a module apart), as deep along either of its axes: the search takes the
  profile along ``u`` minus the profile along the perpendicular at the same lags, which
  cancels them (without it, motions near a module axis came out at twice their length or
  pulled onto the axis). A minimum shallower than :data:`MIN_DEPTH` is not a motion: where
  the difference finds only such a one, the plain profile's deepest minimum is taken (the
  difference can cancel a motion close to a module axis), and where that is shallow too
  there is no estimate. The autocorrelation of any directional derivative is a quadratic
  form in the three autocorrelations of the two gradient components, so the fan costs three
  inverse transforms. A local minimum of comparable depth at half the deepest lag is
  offered as well (:attr:`MotionEstimate.motions`).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt
from scipy.ndimage import map_coordinates

from .admm import ADMMParams, ADMMResult, TVDeconvolution, solve_tv_admm
from .operators import CircularConvolution, irfft2, rfft2
from .optics import CameraModel, fringe_transfer_function

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complexfloating[Any, Any]]

#: Structure-tensor anisotropy above which a reconstruction counts as blurred along a line.
MIN_ANISOTROPY = 0.35
#: The length search: half-width and step (degrees) of the fan of directions about the
#: tensor's, and the lags searched (pixels of the scanned grid), in steps of LAG_STEP_PX.
FAN_DEG = 15.0
FAN_STEP_DEG = 3.0
MIN_LAG_PX = 2.0
MAX_LAG_FRACTION = 0.2  # of the image's smaller side
LAG_STEP_PX = 0.5
#: The autocorrelation minimum (relative to lag 0) a motion must reach to be believed.
MIN_DEPTH = 0.05
#: A minimum at half the deepest lag is offered too when it is at least this deep, relative.
HALF_LAG_DEPTH = 0.5
#: The deblurring solve: ``tau`` divided by this, iterations multiplied by this.
TAU_FACTOR = 30.0
ITERATIONS_FACTOR = 3
#: The deblurred image is read enlarged this many times too (its modules are a few pixels).
UPSCALE = 2


def motion_transfer(
    shape: tuple[int, int], *, length_px: float, angle_deg: float, dtype: npt.DTypeLike = np.float32
) -> FloatArray:
    """The half-spectrum transfer function of a uniform motion ``length_px`` long (sensor
    pixels) at ``angle_deg`` (from the column axis towards the row axis), centred: a box,
    ``sinc(L (f_row sin a + f_col cos a))``, real and even. Length 0 is the identity."""
    if not (math.isfinite(length_px) and length_px >= 0):
        raise ValueError(f"motion length must be a finite number >= 0 pixels, got {length_px}")
    if not math.isfinite(angle_deg):
        raise ValueError(f"motion angle must be finite, got {angle_deg}")
    rows, cols = shape
    a = math.radians(angle_deg)
    fr = np.fft.fftfreq(rows)[:, None]
    fc = np.fft.rfftfreq(cols)[None, :]
    return np.sinc(length_px * (fr * math.sin(a) + fc * math.cos(a))).astype(dtype)


class MotionBlur(CircularConvolution):
    """The blur of a uniform motion as an operator on the sensor grid (self-adjoint: its
    transfer function is real)."""

    def __init__(self, shape: tuple[int, int], length_px: float, angle_deg: float) -> None:
        super().__init__(
            motion_transfer(shape, length_px=length_px, angle_deg=angle_deg, dtype=np.float64), shape
        )
        self.length_px, self.angle_deg = length_px, angle_deg


@dataclasses.dataclass(frozen=True)
class MotionEstimate:
    """A motion found in an image: the motions to try, best first, each ``(length_px,
    angle_deg)`` (pixels of the scanned grid; degrees from the column axis towards the row
    axis, modulo 180), the structure tensor's anisotropy and the autocorrelation minimum's
    depth (relative to its value at lag 0)."""

    motions: tuple[tuple[float, float], ...]
    anisotropy: float
    depth: float

    def to_dict(self) -> dict[str, Any]:
        return {
            "motions": [[round(length, 1), round(angle, 1)] for length, angle in self.motions],
            "anisotropy": round(self.anisotropy, 3),
            "depth": round(self.depth, 3),
        }


def structure_anisotropy(image: FloatArray) -> tuple[float, float]:
    """The direction of the weakest gradient (degrees, from the column axis towards the row
    axis, in [0, 180)) and the anisotropy ``(l1 - l2) / (l1 + l2)`` of the image's structure
    tensor; a flat image gives (0, 0)."""
    x = np.nan_to_num(np.asarray(image, dtype=np.float32))
    gr = cv2.Sobel(x, cv2.CV_32F, 0, 1)
    gc = cv2.Sobel(x, cv2.CV_32F, 1, 0)
    jrr, jcc, jrc = (float(np.sum(a * b, dtype=np.float64)) for a, b in ((gr, gr), (gc, gc), (gr, gc)))
    trace = jrr + jcc
    if not (trace > 0 and math.isfinite(trace)):
        return 0.0, 0.0
    values, vectors = np.linalg.eigh(np.array([[jrr, jrc], [jrc, jcc]]))
    u = vectors[:, 0]  # (row, col) of the smallest eigenvalue
    angle = math.degrees(math.atan2(u[0], u[1])) % 180.0
    return angle, float((values[1] - values[0]) / trace)


def _gradient_autocorrelations(image: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Autocorrelations of the row and column derivatives and their cross-correlation
    (centred, periodic), from the image's spectrum."""
    x = np.asarray(image, dtype=np.float64)
    shape = (int(x.shape[0]), int(x.shape[1]))
    spectrum = rfft2(x - x.mean())
    fr = np.fft.fftfreq(shape[0])[:, None]
    fc = np.fft.rfftfreq(shape[1])[None, :]
    power = np.abs(spectrum) ** 2
    w2 = (2 * np.pi) ** 2
    out = []
    for weight in (fr * fr, fc * fc, fr * fc):
        out.append(np.fft.fftshift(irfft2((w2 * weight * power).astype(np.float64), shape)))
    return out[0], out[1], out[2]


def _profiles(
    autocorrelations: tuple[FloatArray, FloatArray, FloatArray], angles_deg: FloatArray, lags: FloatArray
) -> FloatArray:
    """The autocorrelation of the derivative along each direction, at each lag along that
    direction, relative to its value at lag 0: ``(directions, lags)``."""
    arr, acc, arc = autocorrelations
    r0, c0 = arr.shape[0] // 2, arr.shape[1] // 2
    out = np.empty((len(angles_deg), len(lags)))
    for n, angle in enumerate(angles_deg):
        a = math.radians(float(angle))
        ur, uc = math.sin(a), math.cos(a)
        zero = ur * ur * arr[r0, c0] + uc * uc * acc[r0, c0] + 2 * ur * uc * arc[r0, c0]
        coords = [r0 + lags * ur, c0 + lags * uc]
        profile = (
            ur * ur * map_coordinates(arr, coords, order=1, mode="wrap")
            + uc * uc * map_coordinates(acc, coords, order=1, mode="wrap")
            + 2 * ur * uc * map_coordinates(arc, coords, order=1, mode="wrap")
        )
        out[n] = profile / zero if zero > 0 else np.nan
    return out


def estimate_motion(image: FloatArray, min_anisotropy: float = MIN_ANISOTROPY) -> MotionEstimate | None:
    """The uniform motion that blurred ``image`` (a reconstruction, any orientation), or
    ``None`` where the image shows none (gradients about as strong in every direction), is
    flat, too small or not finite."""
    x = np.asarray(image, dtype=np.float64)
    if x.ndim != 2 or min(x.shape) < 32 or not np.all(np.isfinite(x)):
        return None
    angle0, anisotropy = structure_anisotropy(x)
    if not anisotropy >= min_anisotropy:
        return None
    arr, acc, arc = _gradient_autocorrelations(x)
    lags = np.arange(MIN_LAG_PX, MAX_LAG_FRACTION * min(x.shape) + LAG_STEP_PX, LAG_STEP_PX)
    angles = (angle0 + np.arange(-FAN_DEG, FAN_DEG + 1e-9, FAN_STEP_DEG)) % 180.0
    table = _profiles((arr, acc, arc), angles, lags)  # (direction, lag)
    # the code's own structure is the same along both of its axes: the perpendicular cancels it
    score: FloatArray = table - _profiles((arr, acc, arc), angles + 90.0, lags)
    if not np.all(np.isfinite(score)):
        return None
    i, k = np.unravel_index(int(np.argmin(score)), score.shape)
    if not -float(table[i, k]) >= MIN_DEPTH:
        # no real minimum there: the difference of two shallow profiles; the plain one's
        i, k = np.unravel_index(int(np.argmin(table)), table.shape)
        score = table
    depth = -float(table[i, k])
    if not depth >= MIN_DEPTH:
        return None
    candidates = [(float(lags[k]), float(angles[i]))]
    # half the deepest lag, in whichever direction of the fan is deepest there
    half = lags[k] / 2
    near = np.abs(lags - half) <= max(1.0, 0.15 * half)
    if half >= MIN_LAG_PX and near.any():
        cols = np.flatnonzero(near)
        sub = score[:, cols]
        hi, hk = np.unravel_index(int(np.argmin(sub)), sub.shape)
        j = int(cols[hk])
        row = score[hi]
        local = 0 < j < len(row) - 1 and row[j] <= row[j - 1] and row[j] <= row[j + 1]
        if local and -row[j] >= HALF_LAG_DEPTH * -float(score[i, k]):
            candidates.append((float(lags[j]), float(angles[hi])))
    return MotionEstimate(tuple(candidates), anisotropy, depth)


def deblur_problem(
    spectrum: ComplexArray,
    camera: CameraModel,
    *,
    distance_mm: float,
    length_px: float,
    angle_deg: float,
    tau: float,
) -> TVDeconvolution:
    """The TV problem of :mod:`pipeline.admm` with the motion in the forward model: transfer
    function ``G B`` (both real, half spectrum), on the normalised measurement ``spectrum``
    of a frame on ``camera``'s grid."""
    shape = (int(camera.shape[0]), int(camera.shape[1]))
    if spectrum.shape != (shape[0], shape[1] // 2 + 1):
        raise ValueError(f"half spectrum of shape {spectrum.shape} does not fit the camera's grid {shape}")
    rdtype = spectrum.real.dtype
    g = fringe_transfer_function(camera, distance_mm, shape=shape, dtype=rdtype)
    b = motion_transfer(shape, length_px=length_px, angle_deg=angle_deg, dtype=rdtype)
    return TVDeconvolution(spectrum, (g * b).astype(rdtype), shape, tau)


def reconstruct_deblurred(
    spectrum: ComplexArray,
    camera: CameraModel,
    *,
    distance_mm: float,
    length_px: float,
    angle_deg: float,
    params: ADMMParams,
    x0: FloatArray | None = None,
) -> ADMMResult:
    """TV-ADMM on the normalised measurement with the motion in the forward model, with the
    given parameters (the caller lowers ``tau`` and raises the iterations, see
    :data:`TAU_FACTOR`), warm-started from ``x0`` (the blurred reconstruction) if given."""
    problem = deblur_problem(
        spectrum, camera, distance_mm=distance_mm, length_px=length_px, angle_deg=angle_deg, tau=params.tau
    )
    return solve_tv_admm(problem, params, x0=x0)
