"""A frame ready for focusing (:class:`PreparedFrame`), what its stages are timed with
(:class:`StageTimer`) and the noise references built from it.

Below :mod:`pipeline.scan` (which makes the frame, :func:`pipeline.scan.prepare`, and
re-exports these names) and beside the stages that start from it, :mod:`pipeline.retry`,
:mod:`pipeline.multicode` and :mod:`pipeline.live`, so they share one type without importing
the scan.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from typing import Any

import numpy as np
import numpy.typing as npt

from .admm import ADMMParams, normalise_spectrum
from .autofocus import LOW_LIGHT_FOCUS_DB, NoiseTrend, low_pass_planes
from .backprop import BackPropagator
from .flicker import FlickerEstimate
from .noise import NoiseEstimate, noise_frame
from .optics import CameraModel
from .options import ScanOptions

FloatArray = npt.NDArray[np.floating[Any]]

#: Below this estimated SNR (dB) the focus search scores each plane against noise alone
#: (pipeline.autofocus, "Noise"); above it the correction changes nothing measurable and
#: would double the cost of every plane.
NOISE_CORRECTED_FOCUS_DB = 10.0
#: Smallest share of signal in the normalised measurement that the TV weight is scaled to.
MIN_SIGNAL_SHARE = 0.3


def signal_share(noise: NoiseEstimate) -> float:
    """``sqrt(signal variance / fringe variance)``: the part of the normalised measurement
    (divided by the noisy fringe RMS) that is signal. ADMM's ``tau`` is meant relative to the
    signal, so the scan multiplies it by this share: noise inflates the normalising RMS and
    would otherwise raise the effective regularisation as the light falls, while noisy
    frames decode at least as well with a smaller ``tau`` as with the default (the README
    gives the measurement). The share never falls below :data:`MIN_SIGNAL_SHARE`.
    """
    if not (math.isfinite(noise.sigma) and noise.fringe_rms > 0):
        return 1.0
    share2 = 1.0 - (noise.sigma / noise.fringe_rms) ** 2
    return max(MIN_SIGNAL_SHARE, math.sqrt(max(share2, 0.0)))


def noise_reference(propagator: BackPropagator, noise: NoiseEstimate) -> BackPropagator | None:
    """The back propagation of a noise-only frame at the estimated level (``None`` when the
    frame is noise-free or the level unknown)."""
    if math.isfinite(noise.sigma) and noise.sigma > 0:
        return BackPropagator(noise_frame(propagator.shape, sigma=noise.sigma), propagator.camera)
    return None


def noise_trend(
    reference: BackPropagator | None, noise: NoiseEstimate, *, metric: str, z_range_mm: tuple[float, float]
) -> NoiseTrend | None:
    """The noise trend the focus search scores against below :data:`NOISE_CORRECTED_FOCUS_DB`."""
    if reference is not None and noise.snr_db < NOISE_CORRECTED_FOCUS_DB:
        return NoiseTrend(reference, metric=metric, z_range_mm=z_range_mm)
    return None


class StageTimer:
    """Milliseconds per stage, each stage timed from the end of the previous one."""

    def __init__(self) -> None:
        self.timings_ms: dict[str, float] = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        now = time.perf_counter()
        self.timings_ms[stage] = round(self.timings_ms.get(stage, 0.0) + (now - self._t) * 1e3, 3)
        self._t = now

    def total(self) -> dict[str, float]:
        out = dict(self.timings_ms)
        out["total"] = round(sum(out.values()), 3)
        return out


@dataclasses.dataclass
class PreparedFrame:
    """A frame ready for focusing: binned, cut to its FFT-friendly window, transformed once,
    with its noise estimate. Every later stage of a scan (full or live) starts from this.
    The noise references the focus search needs are built on first use (a frame that ends
    early, a blank one in a live stream, never pays for them)."""

    data: FloatArray
    camera: CameraModel  # binned and shaped to ``data``
    binning: int
    window: tuple[int, int, int, int]
    propagator: BackPropagator
    noise: NoiseEstimate
    metric: str
    z_range_mm: tuple[float, float]
    timer: StageTimer
    flicker: FlickerEstimate | None = None

    @functools.cached_property
    def reference(self) -> BackPropagator | None:
        return noise_reference(self.propagator, self.noise)

    @functools.cached_property
    def corrected(self) -> NoiseTrend | None:
        return noise_trend(self.reference, self.noise, metric=self.metric, z_range_mm=self.z_range_mm)

    @functools.cached_property
    def focus_planes(self) -> tuple[BackPropagator, NoiseTrend | None]:
        """The planes the focus search scores and the noise trend it scores them against:
        the frame's own, or below :data:`pipeline.autofocus.LOW_LIGHT_FOCUS_DB` both
        low-passed (pipeline.autofocus, "Low light")."""
        if self.reference is not None and self.noise.snr_db < LOW_LIGHT_FOCUS_DB:
            return low_pass_planes(
                self.propagator, reference=self.reference, metric=self.metric, z_range_mm=self.z_range_mm
            )
        return self.propagator, self.corrected

    @functools.cached_property
    def normalised(self) -> tuple[npt.NDArray[np.complexfloating[Any, Any]], float]:
        """The frame's half spectrum divided by its fringe RMS, and that RMS (what ADMM
        takes), from the transform the back propagation already made."""
        return normalise_spectrum(self.propagator.spectrum, self.propagator.shape)

    def admm_params(self, options: ScanOptions, iterations: int | None = None) -> ADMMParams:
        """The scan's ADMM parameters: ``tau`` relative to the signal when the options say so."""
        admm = options.admm
        if options.noise_scaled_tau:
            admm = dataclasses.replace(admm, tau=admm.tau * signal_share(self.noise))
        if iterations is not None:
            admm = dataclasses.replace(admm, iterations=iterations)
        return admm
