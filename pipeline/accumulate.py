"""Accumulation of consecutive frames of a still scene, reset when the scene moves.

Averaging ``k`` frames of a still code divides the noise variance by ``k`` (about 6 dB for
four frames), which the focus search and ADMM need at low light. A code that moves must
not be smeared into its old position, so each new frame ``x`` is compared with the running
mean ``m`` first. The test needs no noise model: for a still scene ``d = x - m`` is noise
alone, white, so the variance of its 4 x 4 block means is 1/16 of the variance of its finest
diagonal Haar detail; a moved (or re-lit) shadow adds structure at the fringe frequencies,
which block means keep and the finest detail mostly does not. The statistic

    motion = 16 var(block_mean_4(d)) / var(haar_hh(d))

is about 1 for a still scene at any noise level (its spread is ``sqrt(2 / blocks)``: 1 % on
a 512 x 512 crop) and grows with the change; above ``threshold`` the accumulation restarts
from the new frame. A uniform change of level (ambient light) is ignored: block means are
compared about their own mean. The test runs on a central crop of at most ``CROP`` pixels a
side, so it costs the same on the full 3072 x 2048 sensor.

A change of brightness (the light stepped, or the exposure loop changed exposure or gain)
scales the whole shadow: the counts scale with ``light x exposure x gain``, so ``d`` holds
the fringes times the change and reads as motion. A frame whose level differs from the
mean's by more than :data:`RELIT_MIN` is tested at the mean's level first (divided by
``level(x) / level(m)``, the ratio of the crops' means: no black level, as the exposure
loop's meter assumes); still there, it is the same scene relit: it is folded in at the mean's
level (``Accumulated.light`` says by how much it was scaled) and the accumulation goes on.
Otherwise the plain test decides (an added uniform light is no motion either). The scene did not move, so what a scan of the mean
found still applies (a scan normalises the frame's level itself: ADMM takes the spectrum over
its fringe RMS).

The mean is a running average over the first ``max_frames`` frames, then an exponential one
with weight ``1 / max_frames`` (noise variance ``1 / (2 max_frames - 1)`` of one frame),
each frame weighted by the inverse of its own noise variance at the mean's level (the
variance of its finest diagonal Haar detail on the crop): frames of one light weigh the
same, and after a step of the light (or of the exposure loop's gain) a noisier frame adds
its signal without drowning the mean's, while a cleaner one takes over at once; the older
frames' share decays by ``1 - 1 / max_frames`` a frame. ``max_frames`` may change between frames (:meth:`FrameAccumulator.resize`: the exposure
loop's accumulation at low light) without losing the mean.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import numpy.typing as npt

from .noise import haar_diagonal_detail

FloatArray = npt.NDArray[np.float32]

#: Side of the central crop the motion test looks at.
CROP = 512
#: Block size of the low-pass half of the test.
BLOCK = 4


@dataclasses.dataclass(frozen=True)
class Accumulated:
    """The frame to scan (the running mean, read-only), how many frames it averages, the
    motion statistic of the newest frame against the previous mean (``None`` for the first;
    at the mean's level where the frame was relit), why the accumulation restarted, if it
    did, and the factor the newest frame's level was over the mean's where it was relit and
    folded in at the mean's level (``None``: folded in as it came)."""

    frame: FloatArray
    frames: int
    motion: float | None
    reset: str | None
    light: float | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "accumulated_frames": self.frames,
            "motion": None if self.motion is None else round(self.motion, 3),
            "accumulation_reset": self.reset,
        }


def motion_statistic(difference: npt.ArrayLike) -> float:
    """``16 var(block means) / var(finest diagonal detail)`` of a frame difference (see the
    module docstring); 1 for white noise, 0 for an all-zero difference."""
    d = np.asarray(difference, dtype=np.float64)
    d = d[_central_crop(d.shape)]
    rows, cols = (d.shape[0] // BLOCK) * BLOCK, (d.shape[1] // BLOCK) * BLOCK
    if rows < 2 * BLOCK or cols < 2 * BLOCK:
        return 0.0 if not np.any(d) else float("inf")  # too small to tell: any change is motion
    d = d[:rows, :cols]
    blocks = d.reshape(rows // BLOCK, BLOCK, cols // BLOCK, BLOCK).mean(axis=(1, 3))
    low = float(np.var(blocks)) * BLOCK * BLOCK
    hh = haar_diagonal_detail(d)
    high = float(np.mean(hh * hh))
    if high <= 0.0:
        return 0.0 if low <= 0.0 else float("inf")
    return low / high


class FrameAccumulator:
    """Running mean of consecutive frames while the scene is still.

    ``max_frames`` 1 turns accumulation off (every frame is scanned alone).
    """

    def __init__(self, max_frames: int = 4, threshold: float = 1.5) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        if not threshold > 1.0:
            raise ValueError(f"the motion threshold must exceed 1 (a still scene's value), got {threshold}")
        self.max_frames = int(max_frames)
        self.threshold = float(threshold)
        self._mean: FloatArray | None = None
        self._scratch: FloatArray | None = None
        self._count = 0
        self._weight = 0.0  # the frames' inverse noise variances, decayed as the mean is

    def reset(self) -> None:
        self._mean, self._scratch, self._count, self._weight = None, None, 0, 0.0

    def resize(self, max_frames: int) -> None:
        """Average up to ``max_frames`` from the next frame on, keeping the mean (a mean of
        more frames than that goes on as an exponential one of ``max_frames``)."""
        if max_frames < 1:
            raise ValueError(f"max_frames must be >= 1, got {max_frames}")
        if self._count > max_frames:  # an exponential mean of fewer frames from now on
            self._weight *= max_frames / self._count
        self.max_frames = int(max_frames)
        self._count = min(self._count, self.max_frames)
        if self.max_frames == 1:
            self.reset()

    def add(self, frame: npt.ArrayLike) -> Accumulated:
        """Fold ``frame`` in and return what to scan. The returned mean is a read-only view,
        valid until the next ``add``. Frame-sized work: one pass to compare (on the central
        crop only) and three in-place passes to update; no frame-sized allocation after the
        first frame."""
        x = np.asarray(frame)
        if self.max_frames == 1:
            return Accumulated(x, 1, None, None)  # type: ignore[arg-type]
        reason: str | None = None
        motion: float | None = None
        light: float | None = None
        if self._mean is None:
            pass
        elif self._mean.shape != x.shape:
            reason = "frame shape changed"
        else:
            crop = _central_crop(x.shape)
            new, mean = x[crop].astype(np.float64), self._mean[crop]
            ratio = relit_ratio(new, mean)
            if ratio is not None:  # another level: the same scene at another brightness?
                motion = motion_statistic(new / ratio - mean)
                light = ratio if motion <= self.threshold else None
            if light is None:  # the same level, or not the same scene at another one
                motion = motion_statistic(new - mean)
                if not motion <= self.threshold:  # NaN counts as motion
                    reason = "motion"
        weight = _inverse_noise(x, light)
        if self._mean is None or reason is not None:
            self._mean = np.array(x, dtype=np.float32)
            self._scratch = np.empty_like(self._mean)
            self._count = 1
            self._weight = weight
        else:
            assert self._scratch is not None
            if self._count >= self.max_frames:  # exponential: the older frames' share decays
                self._weight *= (self.max_frames - 1) / self.max_frames
            self._count = min(self._count + 1, self.max_frames)
            self._weight += weight
            share = weight / self._weight if self._weight > 0 else 1.0 / self._count
            if light is None:
                np.subtract(x, self._mean, out=self._scratch, dtype=np.float32)
            else:  # (x / light - mean): the frame at the mean's level
                np.multiply(self._mean, np.float32(light), out=self._scratch)
                np.subtract(x, self._scratch, out=self._scratch, dtype=np.float32)
                share /= light
            self._scratch *= np.float32(share)
            self._mean += self._scratch
        view = self._mean.view()
        view.flags.writeable = False
        return Accumulated(view, self._count, motion, reason, light)


def _inverse_noise(x: npt.NDArray[Any], light: float | None) -> float:
    """A frame's weight in the mean: the inverse of its noise variance at the mean's level
    (``light``: its level over the mean's), from its finest diagonal Haar detail on the
    central crop; 0 for a frame without a finite, positive one (it then only counts)."""
    hh = haar_diagonal_detail(x[_central_crop(x.shape)])
    variance = float(np.mean(hh * hh))
    if light is not None:
        variance /= light * light
    return 1.0 / variance if np.isfinite(variance) and variance > 0 else 0.0


#: The smallest change of level taken for a relit scene (below it the plain test decides).
RELIT_MIN = 0.02


def relit_ratio(new: npt.NDArray[np.float64], mean: npt.NDArray[np.floating[Any]]) -> float | None:
    """The new frame's level over the mean's (the ratio of their means), where both are
    positive, finite and differ by more than :data:`RELIT_MIN`; ``None`` otherwise."""
    a, b = float(np.mean(new)), float(np.mean(mean, dtype=np.float64))
    if not (np.isfinite(a) and np.isfinite(b) and a > 0 and b > 0):
        return None
    ratio = a / b
    return ratio if abs(ratio - 1.0) > RELIT_MIN else None


def _central_crop(shape: tuple[int, ...]) -> tuple[slice, slice]:
    rows, cols = shape[0], shape[1]
    r0, c0 = max(0, (rows - CROP) // 2), max(0, (cols - CROP) // 2)
    return slice(r0, r0 + CROP), slice(c0, c0 + CROP)
