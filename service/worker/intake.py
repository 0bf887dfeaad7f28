"""Taking a captured frame for scanning: binning, accumulation and the track snapshot.

Taking is serialised by the caller (the worker's take lock, from the mailbox on), so each
frame's ticket, its place in the still-scene accumulator and the track it is given follow
frame order. The frame is binned first, to the factor the scan would choose, so that the
accumulator, its motion test and the private copy each frame needs work on the small frame.
The options, the accumulator and the track snapshot are read under one lock, so a settings
change (:meth:`Intake.configure`, which also drops the track) is seen by a frame whole.

The exposure loop's word on the frame (:class:`~fzascan.service.exposure.FrameLight`, in
``Captured.notes``) is read here: a frame it calls unusable (clipped, or far off the target
while the loop moves away from its controls) is taken as ``skipped`` with that reason, before
any binning, and never folded into the mean nor scanned; the worker counts it. Its
accumulation deepens the accumulator's (never below ``accumulate_frames``; none at all when
that is 1). A change of exposure or gain does not restart the accumulation: the accumulator
folds a relit frame in at the mean's level (:mod:`pipeline.accumulate`), so a still code's
track goes on through the loop's steps.

A frame whose accumulation restarted (motion) marks a change of scene. Until the scan of a
frame from then on is adopted, the track is the scene's before it (the scans of the frames
since are still in flight): a later frame that the motion test finds still against the new
mean is taken as ``track_stale`` and measured afresh, never re-read on that track (its
warm start holds the old code's image, which two iterations would read back).
"""

from __future__ import annotations

import dataclasses
import threading
from typing import NamedTuple

import numpy as np

from fzascan.pipeline.accumulate import Accumulated, FrameAccumulator
from fzascan.pipeline.live import Track
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import InvalidFrameError, ScanOptions, auto_binning, bin_frame, check_frame

from ..exposure import FrameLight
from .capture import Captured
from .track import TrackState


@dataclasses.dataclass(frozen=True)
class Taken:
    """A frame taken for scanning, with everything fixed at take time (in frame order):
    its ``ticket`` in the outbox, the pixels to scan (the binned frame's running mean, a
    private copy), the accumulation, the track and options it is scanned with (``binning``
    1: the frame was binned here by ``binning``, at ``camera``'s pitch), or why it cannot be
    scanned (``error``), or why it is not (``skipped``: the exposure loop's
    :attr:`~fzascan.service.exposure.FrameLight.unusable`)."""

    ticket: int
    captured: Captured
    track: Track | None
    options: ScanOptions
    pixels: np.ndarray | None = None
    stack: Accumulated | None = None
    binning: int = 1  # frame pixels per scanned pixel (a side), binned at take time
    camera: CameraModel | None = None  # the camera at the scanned pixels' pitch
    error: str | None = None
    skipped: str | None = None
    track_stale: bool = False  # the scene changed since the frames the track was adopted from


class Binned(NamedTuple):
    """A frame binned for scanning: the pixels, the camera at their pitch, the factor, and
    the options the scan then takes (its binning done)."""

    pixels: np.ndarray
    camera: CameraModel
    factor: int
    options: ScanOptions


def binning_factor(sensor: CameraModel, shape: tuple[int, int], options: ScanOptions) -> int:
    """The factor a frame of ``shape`` from ``sensor`` (the camera at the frame's pixel pitch)
    is binned by before it is scanned: the scan's choice (``auto``) or the configured one."""
    rows, cols = shape
    factor = (
        auto_binning(sensor, (rows, cols), options.z_range_mm[1])
        if options.binning == "auto"
        else int(options.binning)
    )
    return max(1, min(factor, rows, cols))


def bin_for_scan(
    raw: np.ndarray, camera: CameraModel, options: ScanOptions, *, sensor_binning: int = 1
) -> Binned:
    """A frame whose pixels span ``sensor_binning`` sensor pixels of ``camera`` a side, binned
    by the factor the scan would choose."""
    sensor = camera.binned(sensor_binning)
    factor = binning_factor(sensor, (int(raw.shape[0]), int(raw.shape[1])), options)
    return Binned(
        bin_frame(raw, factor), sensor.binned(factor), factor, dataclasses.replace(options, binning=1)
    )


def light_of(captured: Captured) -> FrameLight | None:
    """The exposure loop's word on ``captured`` (None: no loop saw it)."""
    return next((n for n in captured.notes if isinstance(n, FrameLight)), None)


class Intake:
    """Frames in, :class:`Taken` frames out, with the stream's accumulation and track."""

    def __init__(
        self,
        *,
        camera: CameraModel,
        options: ScanOptions,
        tracks: TrackState,
        accumulate_frames: int = 1,
        motion_threshold: float = 1.5,
    ) -> None:
        self.camera = camera
        self.tracks = tracks
        self._lock = threading.Lock()  # options, accumulator, motion probe; the track snapshot
        self._options = options
        self._frames = accumulate_frames  # configured; the exposure loop may ask for more
        self._accumulator = FrameAccumulator(accumulate_frames, motion_threshold)
        self._motion = FrameAccumulator(2, motion_threshold)  # the motion test alone
        self._changed_at: int | None = None  # the newest frame whose accumulation restarted

    @property
    def options(self) -> ScanOptions:
        with self._lock:
            return self._options

    @property
    def accumulator(self) -> FrameAccumulator:
        with self._lock:
            return self._accumulator

    def configure(
        self,
        options: ScanOptions,
        accumulate_frames: int | None = None,
        motion_threshold: float | None = None,
    ) -> None:
        """New options (and accumulation, where given) for the frames taken from now on; the
        track is dropped, so the next frame is scanned afresh with them."""
        with self._lock:
            self._options = options
            acc = self._accumulator
            frames = self._frames if accumulate_frames is None else accumulate_frames
            threshold = acc.threshold if motion_threshold is None else motion_threshold
            if (frames, threshold) != (self._frames, acc.threshold):
                self._accumulator = FrameAccumulator(frames, threshold)  # a new one starts empty
                self._frames = frames
            self.tracks.reset()

    def take(self, captured: Captured, ticket: int) -> Taken:
        """Bin and accumulate ``captured`` and give it the current track; never raises for a
        frame that cannot be scanned (the :class:`Taken` says why)."""
        with self._lock:
            options, accumulator = self._options, self._accumulator
            track, adopted = self.tracks.snapshot()
            frames = self._frames
            if frames == 1 and self._motion.threshold != accumulator.threshold:
                self._motion = FrameAccumulator(2, accumulator.threshold)
            motion = self._motion
        frame = captured.frame
        light = light_of(captured)
        if light is not None and light.unusable is not None:
            return Taken(ticket, captured, track, options, skipped=light.unusable)
        if frames > 1:  # the loop's accumulation at low light deepens the configured one
            depth = max(frames, light.accumulate_frames if light is not None else 1)
            if depth != accumulator.max_frames:
                accumulator.resize(depth)
        try:
            raw = check_frame(frame.pixels)
            # a frame the camera binned (or a Bayer plane) has coarser pixels than the sensor
            binned = bin_for_scan(raw, self.camera, options, sensor_binning=max(1, int(frame.sensor_binning)))
        except InvalidFrameError as exc:
            return Taken(ticket, captured, track, options, error=f"frame {frame.sequence}: {exc}")
        # the running mean of a still scene (the frame itself when accumulation is off or
        # the scene moved); a private copy, since the next frame updates the mean in place
        stack = accumulator.add(binned.pixels)
        pixels = stack.frame if stack.frame is binned.pixels else np.array(stack.frame)
        if accumulator.max_frames == 1:
            # no accumulation, but the tracked path still needs the motion test
            probe = motion.add(binned.pixels)
            stack = dataclasses.replace(stack, motion=probe.motion, reset=probe.reset)
        if stack.reset is not None:
            self._changed_at = frame.sequence
        changed = self._changed_at
        stale = track is not None and changed is not None and (adopted is None or adopted < changed)
        return Taken(
            ticket,
            captured,
            track,
            binned.options,
            pixels=pixels,
            stack=stack,
            binning=binned.factor,
            camera=binned.camera,
            track_stale=stale,
        )
