"""Replay a recording as if it were a camera, with faults on request.

Timing: ``fps=None`` plays at the recording's own timestamps, a number plays at that rate,
``0`` as fast as the reader reads. ``loop=True`` starts over at the end (sequence numbers
keep counting); otherwise reading past the end raises :class:`EndOfRecording`.

Faults (``faults=[{"kind": ..., "at": frame index, ...}]``), each once per pass:

``drop``        the frame never arrives (counted as dropped)
``corrupt``     the frame arrives damaged: :class:`CorruptFrame`
``stall``       nothing arrives for ``duration_s``: reads time out meanwhile
``disconnect``  the camera is gone for ``duration_s``: :class:`DeviceGone`, then the
                driver reconnects with backoff and goes on from the next frame

A frame file that is missing or undecodable in the recording itself is reported as a
:class:`CorruptFrame` too, and the replay goes on.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
from collections.abc import Mapping, Sequence
from typing import Any

from .base import (
    BaseDriver,
    ControlLimits,
    CorruptFrame,
    DeviceGone,
    DriverError,
    EndOfStream,
    Frame,
    FrameTimeout,
    UnsupportedControl,
)
from .frame_files import FrameFileError
from .recording import Recording, read_recording

FAULT_KINDS = ("drop", "corrupt", "stall", "disconnect")


class EndOfRecording(EndOfStream):
    """The recording has no more frames (and ``loop`` is off)."""


@dataclasses.dataclass(frozen=True)
class Fault:
    kind: str
    at: int
    duration_s: float = 0.0

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Fault:
        kind = data.get("kind")
        if kind not in FAULT_KINDS:
            raise ValueError(f"fault kind must be one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        at = data.get("at")
        if isinstance(at, bool) or not isinstance(at, int) or at < 0:
            raise ValueError(f"fault 'at' must be a frame index >= 0, got {at!r}")
        duration = float(data.get("duration_s", 0.0))
        if not (math.isfinite(duration) and duration >= 0):
            raise ValueError(f"fault duration_s must be >= 0, got {duration}")
        if kind in ("stall", "disconnect") and duration <= 0:
            raise ValueError(f"a {kind} fault needs duration_s > 0")
        return cls(kind, at, duration)


class ReplayDriver(BaseDriver):
    """A recording played as a camera. Its only control is the playback rate: a recording
    cannot be re-exposed, so exposure and gain are not controls here (an exposure controller
    finds them missing from :meth:`supported_controls`)."""

    controls = frozenset({"frame_rate"})

    def __init__(
        self,
        source: str | os.PathLike[str],
        *,
        fps: float | None = None,
        loop: bool = False,
        faults: Sequence[Mapping[str, Any] | Fault] = (),
    ) -> None:
        super().__init__(camera_id=f"replay:{os.fspath(source)}")
        if fps is not None and not (math.isfinite(fps) and fps >= 0):
            raise ValueError(f"replay fps must be >= 0, got {fps}")
        self.source = source
        self.fps = fps
        self.loop = loop
        self.faults = [f if isinstance(f, Fault) else Fault.from_dict(f) for f in faults]
        self.recording: Recording = read_recording(source)
        if not self.recording.frames:
            raise DriverError(f"{source}: the recording has no frames")
        self.camera = self.recording.camera
        self._index = 0
        self._pass = 0
        self._next_due = 0.0
        self._blocked_until = 0.0
        self._fired: set[tuple[int, int]] = set()

    def _start(self) -> None:
        self._next_due = time.monotonic()

    def _reconnect(self) -> None:
        if time.monotonic() < self._blocked_until:
            raise DeviceGone(f"{self.camera_id}: still disconnected")
        self._next_due = time.monotonic()  # a camera that comes back streams live again

    def _interval(self, index: int) -> float:
        """Seconds from frame ``index`` to the next one."""
        if self.fps is not None:
            return 1.0 / self.fps if self.fps > 0 else 0.0
        frames = self.recording.frames
        if index + 1 < len(frames):
            return frames[index + 1].timestamp_s - frames[index].timestamp_s
        span = frames[-1].timestamp_s - frames[0].timestamp_s
        return span / (len(frames) - 1) if len(frames) > 1 else 0.0

    def _advance(self) -> None:
        self._next_due += self._interval(self._index)
        self._index += 1
        if self._index >= len(self.recording.frames) and self.loop:
            self._index = 0
            self._pass += 1

    def _fault(self, index: int) -> Fault | None:
        for fault in self.faults:
            if fault.at == index and (self._pass, index) not in self._fired:
                self._fired.add((self._pass, index))
                return fault
        return None

    def _sleep_until(self, t: float, deadline: float, why: str) -> None:
        """Sleep until ``t``; a ``t`` past the deadline is a timeout at the deadline."""
        if t > deadline:
            time.sleep(max(0.0, deadline - time.monotonic()))
            raise FrameTimeout(f"{self.camera_id}: no frame within the timeout{why}")
        time.sleep(max(0.0, t - time.monotonic()))

    def _read(self, deadline: float) -> Frame:
        while True:
            if self._index >= len(self.recording.frames):
                raise EndOfRecording(f"{self.camera_id}: end of recording after {len(self.recording)} frames")
            self._sleep_until(self._blocked_until, deadline, " (stalled)")
            self._sleep_until(self._next_due, deadline, "")
            index = self._index
            fault = self._fault(index)
            if fault is not None and fault.kind == "stall":
                self._blocked_until = time.monotonic() + fault.duration_s
                self._next_due = self._blocked_until
                continue
            if fault is not None and fault.kind == "disconnect":
                self._blocked_until = time.monotonic() + fault.duration_s
                raise DeviceGone(f"{self.camera_id}: camera disconnected (injected)")
            entry = self.recording.frames[index]
            self._advance()
            if fault is not None and fault.kind == "drop":
                self.stats.dropped += 1
                continue
            if fault is not None and fault.kind == "corrupt":
                raise CorruptFrame(f"{self.camera_id}: frame {index} arrived corrupt (injected)")
            try:
                pixels = self.recording.read(index)
            except FrameFileError as exc:
                raise CorruptFrame(f"{self.camera_id}: frame {index} ({entry.file}): {exc}") from None
            return Frame(
                pixels=pixels,
                sequence=self.next_sequence(),
                timestamp_s=time.monotonic(),
                camera_id=self.camera_id,
                pixel_format="Mono16" if pixels.dtype.itemsize > 1 else "Mono8",
                truth=entry.truth,
            )

    def _get_control(self, name: str) -> Any:
        return self.fps

    def _control_limits(self, name: str) -> ControlLimits:
        return ControlLimits(minimum=0.0)  # frame_rate: 0 plays as fast as the reader reads

    def _set_control(self, name: str, value: Any) -> None:
        rate = float(value)
        if not (math.isfinite(rate) and rate >= 0):
            raise UnsupportedControl(f"{self.camera_id}: frame_rate must be >= 0, got {value!r}")
        self.fps = rate
        self._next_due = time.monotonic()
