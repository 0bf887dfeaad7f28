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

The mean is a running average over the first ``max_frames`` frames, then an exponential one
with weight ``1 / max_frames`` (noise variance ``1 / (2 max_frames - 1)`` of one frame).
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
    motion statistic of the newest frame against the previous mean (``None`` for the first),
    and why the accumulation restarted, if it did."""

    frame: FloatArray
    frames: int
    motion: float | None
    reset: str | None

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

    def reset(self) -> None:
        self._mean, self._scratch, self._count = None, None, 0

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
        if self._mean is None:
            pass
        elif self._mean.shape != x.shape:
            reason = "frame shape changed"
        else:
            crop = _central_crop(x.shape)
            motion = motion_statistic(x[crop].astype(np.float64) - self._mean[crop])
            if not motion <= self.threshold:  # NaN counts as motion
                reason = "motion"
        if self._mean is None or reason is not None:
            self._mean = np.array(x, dtype=np.float32)
            self._scratch = np.empty_like(self._mean)
            self._count = 1
        else:
            assert self._scratch is not None
            self._count = min(self._count + 1, self.max_frames)
            np.subtract(x, self._mean, out=self._scratch, dtype=np.float32)
            self._scratch *= np.float32(1.0 / self._count)
            self._mean += self._scratch
        view = self._mean.view()
        view.flags.writeable = False
        return Accumulated(view, self._count, motion, reason)


def _central_crop(shape: tuple[int, ...]) -> tuple[slice, slice]:
    rows, cols = shape[0], shape[1]
    r0, c0 = max(0, (rows - CROP) // 2), max(0, (cols - CROP) // 2)
    return slice(r0, r0 + CROP), slice(c0, c0 + CROP)
