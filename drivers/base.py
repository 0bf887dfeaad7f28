"""What every capture driver provides: the :class:`Driver` protocol, :class:`Frame`, the
statistics, the errors, and the reconnect-with-backoff policy they share.

A driver is opened and closed (a context manager), started and stopped, and read one frame
at a time with a timeout it never overruns. Faults are reported, not raised past the
driver's own error types: :class:`FrameTimeout` when no frame came in time,
:class:`CorruptFrame` when one came damaged (the stream goes on), :class:`DeviceGone` when
the camera vanished (the driver reopens it with backoff on later reads).
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from types import TracebackType
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

#: The controls a driver may support, with their units.
CONTROLS = {
    "exposure_us": "exposure time, microseconds",
    "gain_db": "analogue gain, dB",
    "black_level": "black level offset, ADU",
    "frame_rate": "acquisition frame rate, frames per second",
    "roi": "region of interest (x, y, width, height), pixels",
    "pixel_format": "pixel format name (Mono8, Mono12, Mono16, Mono12Packed, ...)",
    "binning": "sensor binning (horizontal, vertical), pixels per output pixel",
    "throughput_limit_bps": "device link throughput limit, bytes per second",
    "trigger": "trigger mode: off (free running), software or hardware",
    "auto_exposure": "the camera's own automatic exposure and gain: off or continuous",
}

#: What ``auto_exposure`` takes: ``off`` while the service sets exposure and gain itself,
#: ``continuous`` while the camera's own loop drives them.
AutoExposure = Literal["off", "continuous"]
AUTO_EXPOSURE_MODES: tuple[AutoExposure, ...] = ("off", "continuous")


class DriverError(RuntimeError):
    """A capture fault, with a message fit for a log line and ``/health``."""


class FrameTimeout(DriverError):
    """No frame arrived within the timeout."""


class CorruptFrame(DriverError):
    """A frame arrived damaged (incomplete buffer, undecodable file); the stream goes on."""


class DeviceGone(DriverError):
    """The camera disappeared; reads keep trying to reopen it with backoff."""


class EndOfStream(DriverError):
    """The source has no more frames and never will (a recording played to its end); the
    consumer stops reading."""


class UnsupportedControl(DriverError):
    """A control this driver (or camera) does not have, or a value it refuses."""


@dataclasses.dataclass(frozen=True)
class Frame:
    """One captured frame, immutable once published: the pixel array is read-only.

    ``timestamp_s`` is monotonic (``time.monotonic()`` at arrival, or the recording's time
    for replays). ``truth`` is the ground truth a recording carries, if any.
    ``sensor_binning`` is how many sensor pixels along each side one frame pixel spans: the
    camera's own binning times 2 for a Bayer mosaic reduced to one plane. A consumer that
    models the optics needs the camera at that binning (``CameraModel.binned``): the pixel
    pitch grows with it.
    """

    pixels: npt.NDArray[Any]
    sequence: int
    timestamp_s: float
    camera_id: str
    pixel_format: str
    exposure_us: float | None = None
    gain_db: float | None = None
    truth: Mapping[str, Any] | None = None
    sensor_binning: int = 1

    def __post_init__(self) -> None:
        pixels = np.asarray(self.pixels)
        if pixels.ndim != 2:
            raise ValueError(f"a frame is 2-D, got shape {pixels.shape}")
        if pixels.flags.writeable:
            # a read-only view: drivers hand over arrays they never touch again
            pixels = pixels.view()
            pixels.setflags(write=False)
        object.__setattr__(self, "pixels", pixels)


@dataclasses.dataclass
class DriverStats:
    """Acquisition statistics; ``fps`` is measured over the last frames delivered.

    The stream counters are for drivers with a buffer stream (Aravis): ``completed``
    buffers arrived whole, ``incomplete`` ones lost data on the way (missing packets,
    timeout, size mismatch), ``failed`` ones were aborted or cleared, ``underruns`` counts
    the frames the camera had no free buffer for (as the library reports it) and
    ``starved`` the reads that found no buffer queued for the camera. Non-successful
    buffers are dropped, never delivered. ``unpack_ms`` is the mean time to turn a buffer
    into a frame over the last frames, ``link_mbps`` the measured USB link speed.
    """

    delivered: int = 0
    dropped: int = 0
    incomplete: int = 0
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    completed: int = 0
    failed: int = 0
    underruns: int = 0
    starved: int = 0
    link_mbps: float | None = None
    last_error: str | None = None
    _times: deque[float] = dataclasses.field(default_factory=lambda: deque(maxlen=32), repr=False)
    _unpack_s: deque[float] = dataclasses.field(default_factory=lambda: deque(maxlen=32), repr=False)

    def delivered_at(self, t: float) -> None:
        self.delivered += 1
        self._times.append(t)

    def unpacked_in(self, seconds: float) -> None:
        self._unpack_s.append(seconds)

    @property
    def unpack_ms(self) -> float | None:
        return 1e3 * sum(self._unpack_s) / len(self._unpack_s) if self._unpack_s else None

    @property
    def fps(self) -> float:
        if len(self._times) < 2:
            return 0.0
        span = self._times[-1] - self._times[0]
        return (len(self._times) - 1) / span if span > 0 else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "delivered": self.delivered,
            "dropped": self.dropped,
            "incomplete": self.incomplete,
            "timeouts": self.timeouts,
            "disconnects": self.disconnects,
            "reconnects": self.reconnects,
            "completed": self.completed,
            "failed": self.failed,
            "underruns": self.underruns,
            "starved": self.starved,
            "unpack_ms": None if self.unpack_ms is None else round(self.unpack_ms, 3),
            "link_mbps": self.link_mbps,
            "fps": round(self.fps, 3),
            "last_error": self.last_error,
        }


@dataclasses.dataclass(frozen=True)
class ControlLimits:
    """What a control accepts: its bounds (``None``: not known, or unbounded) and whether it
    can be written now (a camera may expose a control read-only, or lock it while its own
    automatic mode drives it). An exposure controller clamps what it asks to the bounds."""

    minimum: float | None = None
    maximum: float | None = None
    writable: bool = True

    def clamp(self, value: float) -> float:
        """``value`` within the bounds."""
        if self.minimum is not None:
            value = max(value, self.minimum)
        if self.maximum is not None:
            value = min(value, self.maximum)
        return value


def settle_s(
    *, old_exposure_us: float | None, new_exposure_us: float | None, frame_rate: float | None
) -> float:
    """How long after a change of exposure or gain a frame must arrive to be taken as exposed
    with the new values: the new exposure itself, after the frame that may have been under
    way at the change (the longer of the old exposure and one frame period). A camera applies
    a change from the next frame it starts; this errs towards giving the old values to a frame
    that straddles the change."""
    period_s = 1.0 / frame_rate if frame_rate and math.isfinite(frame_rate) and frame_rate > 0 else 0.0
    old_s = (old_exposure_us or 0.0) / 1e6
    new_s = (new_exposure_us or 0.0) / 1e6
    return new_s + max(old_s, period_s)


class ExposureHistory:
    """The exposure and gain in force over time, so that each frame carries the values it was
    exposed with rather than the values last asked for.

    Each change takes effect from a time on the frames' clock (``timestamp_s``, monotonic):
    :meth:`at` gives a frame the values of the latest change that took effect at or before the
    frame's time. Frames are read in order, so older changes are dropped once a frame is past
    them. Thread-safe: a control change and a read may come from different threads.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._changes: deque[tuple[float, float | None, float | None]] = deque([(-math.inf, None, None)])

    def reset(self, exposure_us: float | None, gain_db: float | None) -> None:
        """The values in force for every frame from now on (at open, or a change made while
        nothing streams)."""
        with self._lock:
            self._changes = deque([(-math.inf, exposure_us, gain_db)])

    @property
    def latest(self) -> tuple[float | None, float | None]:
        """The values last set, whether or not a frame carries them yet."""
        with self._lock:
            _, exposure_us, gain_db = self._changes[-1]
        return exposure_us, gain_db

    def change(
        self, *, from_s: float, exposure_us: float | None = None, gain_db: float | None = None
    ) -> None:
        """New values (``None``: unchanged) for frames from ``from_s`` on."""
        with self._lock:
            last_s, last_exposure, last_gain = self._changes[-1]
            self._changes.append(
                (
                    max(from_s, last_s),  # changes take effect in the order they were made
                    last_exposure if exposure_us is None else exposure_us,
                    last_gain if gain_db is None else gain_db,
                )
            )
            while len(self._changes) > 64:  # a burst of changes with no frame read between
                self._changes.popleft()

    def at(self, t_s: float) -> tuple[float | None, float | None]:
        """``(exposure_us, gain_db)`` for a frame of time ``t_s``."""
        with self._lock:
            while len(self._changes) > 1 and self._changes[1][0] <= t_s:
                self._changes.popleft()
            _, exposure_us, gain_db = self._changes[0]
        return exposure_us, gain_db


@runtime_checkable
class Driver(Protocol):
    """The capture protocol. ``read`` returns within ``timeout_s`` or raises a
    :class:`DriverError`; controls not in :meth:`supported_controls` raise
    :class:`UnsupportedControl`."""

    camera_id: str
    stats: DriverStats
    #: True while the camera is unplugged or unreachable (reads retry with backoff)
    gone: bool
    #: the camera model a source knows it was made with (a recording's manifest), else None
    camera: Any

    def open(self) -> None: ...
    def close(self) -> None: ...
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def read(self, timeout_s: float) -> Frame: ...
    def supported_controls(self) -> frozenset[str]: ...
    def get_control(self, name: str) -> Any: ...
    def set_control(self, name: str, value: Any) -> None: ...
    def control_limits(self, name: str) -> ControlLimits: ...
    def __enter__(self) -> Driver: ...
    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class Backoff:
    """Exponential backoff between reconnect attempts: ``initial_s``, doubling up to
    ``max_s``; :meth:`reset` after a success."""

    def __init__(self, initial_s: float = 0.1, max_s: float = 1.0) -> None:
        self.initial_s, self.max_s = initial_s, max_s
        self.delay_s = initial_s
        self.next_attempt = 0.0

    def ready(self, now: float) -> bool:
        return now >= self.next_attempt

    def failed(self, now: float) -> None:
        self.next_attempt = now + self.delay_s
        self.delay_s = min(self.delay_s * 2, self.max_s)

    def reset(self) -> None:
        self.delay_s = self.initial_s
        self.next_attempt = 0.0


class BaseDriver:
    """Common state and the control bookkeeping; subclasses implement the device part:
    ``_open``, ``_close``, ``_start``, ``_stop``, ``_read(deadline)`` and the controls."""

    controls: frozenset[str] = frozenset()
    #: consecutive timeouts after which the camera is taken for gone and reopened (0: never)
    gone_after_timeouts: int = 0

    def __init__(self, camera_id: str) -> None:
        self.camera_id = camera_id
        self.stats = DriverStats()
        self.backoff = Backoff()
        self.is_open = False
        self.running = False
        self.gone = False
        self.camera: Any = None  # a CameraModel where the source knows it (recordings)
        self._sequence = 0
        self._consecutive_timeouts = 0
        self._lock = threading.Lock()

    # context manager
    def __enter__(self) -> BaseDriver:
        self.open()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def open(self) -> None:
        if not self.is_open:
            self._open()
            self.is_open = True

    def close(self) -> None:
        if self.running:
            self.stop()
        if self.is_open:
            self._close()
            self.is_open = False

    def start(self) -> None:
        if not self.is_open:
            self.open()
        if not self.running:
            self._start()
            self.running = True

    def stop(self) -> None:
        if self.running:
            self.running = False
            self._stop()

    def read(self, timeout_s: float) -> Frame:
        """The next frame, or a :class:`DriverError` within ``timeout_s``."""
        if not (math.isfinite(timeout_s) and timeout_s >= 0):
            raise ValueError(f"timeout must be a finite number >= 0, got {timeout_s}")
        if not self.running:
            raise DriverError(f"{self.camera_id}: acquisition is not started")
        deadline = time.monotonic() + timeout_s
        with self._lock:
            if self.gone:
                self._try_reconnect(deadline)
            try:
                frame = self._read(deadline)
            except FrameTimeout as exc:
                self.stats.timeouts += 1
                self.stats.last_error = str(exc)
                self._consecutive_timeouts += 1
                if self.gone_after_timeouts and self._consecutive_timeouts >= self.gone_after_timeouts:
                    # a camera that stopped sending without saying so: reopen it
                    self._mark_gone(f"{self.camera_id}: {self._consecutive_timeouts} timeouts in a row")
                raise
            except CorruptFrame as exc:
                self.stats.incomplete += 1
                self.stats.last_error = str(exc)
                raise
            except DeviceGone as exc:
                self._mark_gone(str(exc))
                raise
            self._consecutive_timeouts = 0
            self.stats.delivered_at(time.monotonic())
            return frame

    def _mark_gone(self, message: str) -> None:
        if not self.gone:
            self.stats.disconnects += 1
        self.gone = True
        self.stats.last_error = message
        self.backoff.failed(time.monotonic())

    def _try_reconnect(self, deadline: float) -> None:
        now = time.monotonic()
        if not self.backoff.ready(now):
            wait = min(self.backoff.next_attempt, deadline) - now
            if wait > 0:
                time.sleep(wait)
            if time.monotonic() < self.backoff.next_attempt:
                raise DeviceGone(f"{self.camera_id}: camera gone; next reconnect attempt pending")
        try:
            self._reconnect()
        except DriverError as exc:
            self.backoff.failed(time.monotonic())
            self.stats.last_error = str(exc)
            raise DeviceGone(f"{self.camera_id}: reconnect failed: {exc}") from None
        self.gone = False
        self._consecutive_timeouts = 0
        self.backoff.reset()
        self.stats.reconnects += 1

    def next_sequence(self) -> int:
        seq = self._sequence
        self._sequence += 1
        return seq

    # controls
    def supported_controls(self) -> frozenset[str]:
        return self.controls

    def _check_control(self, name: str) -> None:
        if name not in CONTROLS:
            raise UnsupportedControl(f"unknown control {name!r}; known: {', '.join(CONTROLS)}")
        if name not in self.supported_controls():
            raise UnsupportedControl(f"{self.camera_id}: this driver does not support {name!r}")

    def get_control(self, name: str) -> Any:
        self._check_control(name)
        return self._get_control(name)

    def set_control(self, name: str, value: Any) -> None:
        self._check_control(name)
        self._set_control(name, value)

    def control_limits(self, name: str) -> ControlLimits:
        """The bounds and writability of a supported control (:class:`UnsupportedControl`
        for another)."""
        self._check_control(name)
        return self._control_limits(name)

    # the device part; the defaults suit sources without a device to open (replay, sim)
    def _open(self) -> None:
        pass

    def _close(self) -> None:
        pass

    def _start(self) -> None:
        pass

    def _stop(self) -> None:
        pass

    def _read(self, deadline: float) -> Frame:
        raise NotImplementedError

    def _reconnect(self) -> None:
        """Reopen after :class:`DeviceGone` and restart acquisition if it was running."""
        try:
            self._close()
        except DriverError:
            pass
        self._open()
        if self.running:
            self._start()

    def _get_control(self, name: str) -> Any:
        raise UnsupportedControl(f"{self.camera_id}: {name!r} cannot be read")

    def _set_control(self, name: str, value: Any) -> None:
        raise UnsupportedControl(f"{self.camera_id}: {name!r} cannot be set")

    def _control_limits(self, name: str) -> ControlLimits:
        return ControlLimits()
