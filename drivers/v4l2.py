"""UVC cameras through Video4Linux2, by OpenCV's ``CAP_V4L2`` backend.

The DFM 37UX178 is a UVC device. Raw frames are requested with ``CAP_PROP_CONVERT_RGB = 0``
and a grey FOURCC (``Y16 `` for 12-bit data in 16-bit words, ``GREY`` for 8-bit), so no
colour conversion touches the fringe signal.

Units: UVC's ``exposure_absolute`` counts 100 us steps, so ``exposure_us`` is divided by
100 on the way in; gain is in the device's own units, ``gain_units_per_db`` of them per dB
(:class:`ControlMap`; the default assumes The Imaging Source's 0.1 dB steps of the 37U
series; check ``v4l2-ctl -l`` on the real camera). Exposure is set with auto exposure off.

OpenCV (Apache 2.0) is already a dependency, so no V4L2 binding with its own licence is
added. No V4L2 device exists on the test machines, so the capture object is a seam
(``capture_factory``): the tests drive the conversion and control mapping with a fake one,
and real-device tests skip without ``/dev/video*``.
"""

from __future__ import annotations

import dataclasses
import glob
import math
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from .base import BaseDriver, CorruptFrame, DeviceGone, DriverError, Frame, FrameTimeout, UnsupportedControl
from .formats import PixelFormatError, unpack


class CaptureLike(Protocol):
    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's names
    def read(self) -> tuple[bool, Any]: ...
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def release(self) -> None: ...


def opencv_capture(device: str) -> CaptureLike:
    import cv2

    return cv2.VideoCapture(device, cv2.CAP_V4L2)


@dataclasses.dataclass(frozen=True)
class ControlMap:
    exposure_unit_us: float = 100.0  # UVC exposure_absolute
    gain_units_per_db: float = 10.0
    auto_exposure_manual: float = 1.0  # V4L2_EXPOSURE_MANUAL through OpenCV


FOURCC = {"Mono16": "Y16 ", "Mono8": "GREY"}


def list_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"))


class V4L2Driver(BaseDriver):
    controls = frozenset({"exposure_us", "gain_db", "frame_rate", "pixel_format", "roi"})

    def __init__(
        self,
        device: str = "/dev/video0",
        pixel_format: str = "Mono16",
        msb_aligned: bool = True,
        control_map: ControlMap | None = None,
        capture_factory: Callable[[str], CaptureLike] = opencv_capture,
    ) -> None:
        super().__init__(camera_id=f"v4l2:{device}")
        if pixel_format not in FOURCC:
            raise ValueError(f"V4L2 pixel format must be one of {', '.join(FOURCC)}, got {pixel_format!r}")
        self.device = device
        self.pixel_format = pixel_format
        self.msb_aligned = msb_aligned
        self.map = control_map or ControlMap()
        self.capture_factory = capture_factory
        self.cap: CaptureLike | None = None
        self._settings: dict[str, Any] = {}

    def _cv2(self) -> Any:
        import cv2

        return cv2

    def _open(self) -> None:
        cv2 = self._cv2()
        cap = self.capture_factory(self.device)
        if not cap.isOpened():
            raise DeviceGone(f"{self.camera_id}: cannot open the device")
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*FOURCC[self.pixel_format]))
        self.cap = cap
        for name, value in self._settings.items():
            self._apply(name, value)

    def _close(self) -> None:
        if self.cap is not None:
            self.cap.release()
        self.cap = None

    # _start/_stop: nothing to do, V4L2 streams from the first read

    def _read(self, deadline: float) -> Frame:
        if self.cap is None:
            raise DeviceGone(f"{self.camera_id}: device not open")
        # OpenCV's V4L2 backend waits in select() for this long: keep it inside our deadline
        cv2 = self._cv2()
        remaining_ms = max(1, int((deadline - time.monotonic()) * 1000))
        self.cap.set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, remaining_ms)
        ok, data = self.cap.read()
        if time.monotonic() > deadline:
            raise FrameTimeout(f"{self.camera_id}: no frame within the timeout")
        if not ok or data is None:
            if not self.cap.isOpened():
                raise DeviceGone(f"{self.camera_id}: device gone")
            raise FrameTimeout(f"{self.camera_id}: no frame")
        pixels = self.convert(np.asarray(data))
        return Frame(
            pixels=pixels,
            sequence=self.next_sequence(),
            timestamp_s=time.monotonic(),
            camera_id=self.camera_id,
            pixel_format="Mono12"
            if (self.pixel_format == "Mono16" and self.msb_aligned)
            else self.pixel_format,
            exposure_us=self._settings.get("exposure_us"),
            gain_db=self._settings.get("gain_db"),
        )

    def convert(self, data: np.ndarray) -> np.ndarray:
        """What OpenCV hands back, as a 2-D integer frame: a 2-D array is taken as is, a
        flat byte buffer is unpacked with the frame size the device reports."""
        cv2 = self._cv2()
        if data.ndim == 2 and data.dtype in (np.uint8, np.uint16):
            pixels = data
        elif data.ndim == 3 and data.shape[2] == 1:
            pixels = data[:, :, 0]
        else:
            assert self.cap is not None
            width = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            try:
                pixels = unpack(data.reshape(-1).view(np.uint8), width, height, self.pixel_format)
            except PixelFormatError as exc:
                raise CorruptFrame(f"{self.camera_id}: {exc}") from None
        if pixels.dtype == np.uint16 and self.msb_aligned:
            pixels = pixels >> 4
        return np.ascontiguousarray(pixels)

    def _get_control(self, name: str) -> Any:
        if name in self._settings:
            return self._settings[name]
        if self.cap is None:
            raise DriverError(f"{self.camera_id}: open the driver first")
        cv2 = self._cv2()
        if name == "exposure_us":
            return self.cap.get(cv2.CAP_PROP_EXPOSURE) * self.map.exposure_unit_us
        if name == "gain_db":
            return self.cap.get(cv2.CAP_PROP_GAIN) / self.map.gain_units_per_db
        if name == "frame_rate":
            return self.cap.get(cv2.CAP_PROP_FPS)
        if name == "pixel_format":
            return self.pixel_format
        raise UnsupportedControl(f"{self.camera_id}: {name!r} cannot be read back")

    def _set_control(self, name: str, value: Any) -> None:
        if self.cap is None:
            raise DriverError(f"{self.camera_id}: open the driver first")
        self._apply(name, value)
        self._settings[name] = value

    def _apply(self, name: str, value: Any) -> None:
        cv2 = self._cv2()
        assert self.cap is not None
        if name == "pixel_format":
            if value not in FOURCC:
                raise UnsupportedControl(f"{self.camera_id}: pixel format must be one of {', '.join(FOURCC)}")
            self.pixel_format = value
            ok = self.cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*FOURCC[value]))
        elif name == "roi":
            x, y, w, h = (int(v) for v in value)
            if x or y:
                raise UnsupportedControl(f"{self.camera_id}: V4L2 sets a frame size, not an offset")
            ok = self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, w) and self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)
        else:
            v = float(value)
            if not (math.isfinite(v) and v >= 0):
                raise UnsupportedControl(f"{self.camera_id}: {name} must be a number >= 0, got {value!r}")
            if name == "exposure_us":
                self.cap.set(cv2.CAP_PROP_AUTO_EXPOSURE, self.map.auto_exposure_manual)
                ok = self.cap.set(cv2.CAP_PROP_EXPOSURE, v / self.map.exposure_unit_us)
            elif name == "gain_db":
                ok = self.cap.set(cv2.CAP_PROP_GAIN, v * self.map.gain_units_per_db)
            else:
                ok = self.cap.set(cv2.CAP_PROP_FPS, v)
        if not ok:
            raise UnsupportedControl(f"{self.camera_id}: the device refused {name} = {value!r}")
