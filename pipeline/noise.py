"""Noise level of a frame, estimated from the frame itself.

An FZA frame's fringes cannot carry spatial frequencies above ``rho_max = R / r1^2``, with
``R`` the distance from the sensor centre to its farthest corner: the local fringe frequency
of a zone pattern at radius ``r`` is ``r / r1'^2``, and ``r1' >= r1`` at every distance. Where
the sampled spectrum reaches beyond ``rho_max`` (both presets: the paper-sim frame's corners of
its spectrum, 40 to 71 cycles/mm), those bins hold noise alone, and for white noise of
variance ``sigma^2`` each bin's power ``|F|^2`` is exponential with mean ``N sigma^2``
(``N`` pixels): ``sigma^2 = median(|F|^2) / (N ln 2)``, the median ignoring the few bins a
mask harmonic or a hot pixel may light up.

When the frame is sampled so coarsely that no such band exists (a frame binned to the zone
plate's limit), the estimate falls back to the median absolute deviation of the finest
diagonal Haar detail (Donoho), which the fringes contaminate somewhat: it then errs high.

The signal-to-noise ratio is reported against the fringe signal (the band-passed variance of
the frame, :func:`pipeline.admm.fringe_rms`), as the simulator's ``gaussian_noise`` defines
it, so that ``snr_db`` of a frame simulated at 25 dB reads about 25.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from .admm import fringe_rms
from .optics import CameraModel
from .record import Noise, dump

FloatArray = npt.NDArray[np.floating[Any]]
ComplexArray = npt.NDArray[np.complexfloating[Any, Any]]

#: Margin beyond rho_max before a bin counts as noise-only (pixel integration, rounding).
FRINGE_MARGIN = 1.08
#: Fewest noise-only bins for the spectral estimate.
MIN_NOISE_BINS = 256


#: How the noise was estimated: from the spectrum beyond any fringe, from the finest Haar
#: detail where no such band exists, or not at all (a frame too small for either).
NoiseMethod = Literal["spectrum", "haar-mad", "none"]


@dataclasses.dataclass(frozen=True)
class NoiseEstimate:
    """``sigma``: noise standard deviation in the frame's units (ADU); ``fringe_rms``: RMS
    of the band-passed frame, noise included; ``snr_db``: fringe signal over noise;
    ``method``: :data:`NoiseMethod`; ``bins``: samples the estimate used."""

    sigma: float
    fringe_rms: float
    snr_db: float
    method: NoiseMethod
    bins: int

    def record(self) -> Noise:
        """The record's ``quality.noise`` (pipeline.record.Noise)."""
        return Noise(
            sigma=self.sigma if math.isfinite(self.sigma) else None,
            snr_db=None if not math.isfinite(self.snr_db) else round(self.snr_db, 2),
            method=self.method,
        )

    def to_dict(self) -> dict[str, Any]:
        return dump(self.record())


def fringe_limit(camera: CameraModel, shape: tuple[int, int]) -> float:
    """Highest spatial frequency (cycles/mm) any fringe of this sensor can have."""
    half_diag = 0.5 * camera.pitch_mm * math.hypot(shape[0], shape[1])
    return half_diag / camera.zone_radius_mm**2


@functools.lru_cache(maxsize=8)
def _noise_band(rows: int, *, cols: int, pitch_mm: float, limit: float) -> npt.NDArray[np.bool_]:
    """Half-spectrum bins beyond the fringe limit (cached: every frame of a stream asks for
    the same grid)."""
    fy = np.fft.fftfreq(rows, d=pitch_mm)[:, None]
    fx = np.fft.rfftfreq(cols, d=pitch_mm)[None, :]
    band = (fy * fy + fx * fx) > (FRINGE_MARGIN * limit) ** 2
    band.flags.writeable = False
    return band


def haar_diagonal_detail(image: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """The finest diagonal Haar detail of an image (cropped to even sides), float64:
    ``(a - b - c + d) / 2`` over each 2 x 2 block. Orthonormal, so for white noise of
    variance ``sigma^2`` it is white noise of the same variance, and it removes every
    constant, linear ramp and row or column pattern: the noise estimate's fallback
    (:func:`estimate_noise`) and the accumulator's motion test (pipeline.accumulate) read
    the noise from it."""
    x = np.asarray(image, dtype=np.float64)
    x = x[: x.shape[0] // 2 * 2, : x.shape[1] // 2 * 2]
    return 0.5 * (x[0::2, 0::2] - x[1::2, 0::2] - x[0::2, 1::2] + x[1::2, 1::2])


def estimate_noise(
    spectrum: ComplexArray, shape: tuple[int, int], camera: CameraModel, *, frame: FloatArray | None = None
) -> NoiseEstimate:
    """Noise of a frame from its half spectrum (``rfft2`` of the frame, pedestal removed).
    ``frame`` is needed only for the fallback when no noise-only band exists."""
    rows, cols = shape
    n = rows * cols
    rms = fringe_rms(spectrum, shape)
    band = _noise_band(rows, cols=cols, pitch_mm=camera.pitch_mm, limit=fringe_limit(camera, shape))
    count = int(np.count_nonzero(band))
    method: NoiseMethod
    if count >= MIN_NOISE_BINS:
        power = np.abs(spectrum[band].astype(np.complex128)) ** 2
        sigma = math.sqrt(float(np.median(power)) / (n * math.log(2.0)))
        method = "spectrum"
    elif frame is not None and min(rows, cols) >= 4:
        hh = haar_diagonal_detail(frame)
        sigma = float(np.median(np.abs(hh))) / 0.6745
        method, count = "haar-mad", int(hh.size)
    else:
        return NoiseEstimate(float("nan"), rms, float("nan"), "none", 0)
    signal_var = rms * rms - sigma * sigma
    if sigma > 0 and signal_var > 0:
        snr_db = 10.0 * math.log10(signal_var / (sigma * sigma))
    elif signal_var > 0:  # fringes and no noise at all
        snr_db = math.inf
    else:  # no fringe above the noise; also a frame with neither (uniform: no shadow to read)
        snr_db = -math.inf
    return NoiseEstimate(sigma, rms, snr_db, method, count)


def noise_frame(
    shape: tuple[int, int], *, sigma: float, dtype: npt.DTypeLike = np.float32, seed: int = 0
) -> FloatArray:
    """White Gaussian noise of ``sigma`` (a fixed seed: the same frame gives the same focus),
    the reference the focus search compares a frame's sharpness with."""
    return _unit_noise((int(shape[0]), int(shape[1])), seed) * np.asarray(sigma, dtype=dtype)


@functools.lru_cache(maxsize=4)
def _unit_noise(shape: tuple[int, int], seed: int) -> FloatArray:
    out = np.random.default_rng(seed).standard_normal(shape, dtype=np.float32)
    out.flags.writeable = False
    return out
