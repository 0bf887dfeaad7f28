"""UVC cameras through Video4Linux2: frames by OpenCV's ``CAP_V4L2`` backend, controls and
format lists by the V4L2 ioctls themselves (:class:`V4L2Device`).

The DFM 37UX178 enumerates as a UVC device by default. **Raw 12-bit data.** What OpenCV's
V4L2 backend (``modules/videoio/src/cap_v4l.cpp``) hands over, read from its source:

- with ``CAP_PROP_CONVERT_RGB`` left on (the default) a ``Y16 `` frame is scaled by 1/256 to
  8 bits and made BGR: the fringe signal's low bits are gone. So it is switched off first,
  and the driver checks the property reads back 0 and that 16-bit frames arrive 16-bit.
- with it off, ``Y16 `` (and ``Y10 ``) come as ``CV_16UC1`` ``height x width``, ``GREY`` as
  ``CV_8UC1``; every other FOURCC the device accepts (``Y12 ``, the Bayer ``RGGB``/``BA81``
  and ``RG16``/``BYR2`` families) comes as the buffer's raw bytes, one row of
  ``bytesused``, which :mod:`drivers.formats` unpacks with the frame size.
- ``CAP_PROP_FORMAT = -1`` is a property of the FFmpeg backend; the V4L2 backend has no
  setter for it (``setProperty`` falls through to the control table and returns false).

So OpenCV is enough for the data (one memcpy inside OpenCV, one into the numpy array). It is
not enough for the controls: it maps only the standard UVC ids and cannot list them, and The
Imaging Source's 37U cameras expose their own, once tiscamera's ``usb37.json`` extension
mapping is loaded (``tcam-uvc-extension-loader``): ``Exposure Time (us)`` (0x0199e201, in
microseconds), ``Gain (dB/100)`` (0x0199e204, hundredths of a dB), ``Trigger Mode``
(0x0199e208) and ``Software Trigger`` (0x0199e209). :class:`V4L2Device` is a direct binding
of the five ioctls needed (``VIDIOC_QUERYCAP``, ``VIDIOC_ENUM_FMT``, ``VIDIOC_QUERYCTRL``,
``VIDIOC_G_CTRL``, ``VIDIOC_S_CTRL``; struct layouts from ``linux/videodev2.h``). The
maintained PyPI binding, linuxpy, is GPL-3.0, which this MIT project does not take on for
five ioctls. Without the extension mapping the standard UVC controls are used:
``Exposure Time, Absolute`` counts 100 us, ``Gain`` is in the device's own units
(``ControlMap.gain_units_per_db``).

Exposure and gain for an exposure controller: :meth:`V4L2Driver.control_limits` converts each
control's range (``VIDIOC_QUERYCTRL``, asked afresh, since its flags change with the automatic
modes) into the driver's units, and says it is writable unless the control is read-only or
grabbed, or inactive because of an automatic mode the driver does not switch off. Setting
exposure or gain switches its automatic mode to manual first; ``auto_exposure`` switches both
to manual (``off``) or to the camera's own (``continuous``: ``Auto Shutter`` / ``Gain Auto`` on
the 37U, aperture priority, else full auto, for UVC's ``Auto Exposure``). Frames carry the
values in force when they were exposed, told apart by the buffer's kernel timestamp (OpenCV's
``CAP_PROP_POS_MSEC``, the monotonic clock) against the time of a change plus a settling time
(:func:`~.base.settle_s`): frames already in the kernel's queue at a change carry the values
before it, exactly; a frame that straddles the change may carry the old ones. While the
camera's own loop drives them the values are re-read at most every ``AUTO_POLL_S``.

No V4L2 device exists on the test machines: the capture object (``capture_factory``) and the
ioctl call (``V4L2Device(ioctl=...)``) are the seams, and the tests drive them with a fake
capture and a fake kernel that answers the ioctls with the real struct layouts.
"""

from __future__ import annotations

import dataclasses
import errno
import fcntl
import glob
import math
import os
import re
import struct
import time
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

from .base import (
    AUTO_EXPOSURE_MODES,
    AutoExposure,
    BaseDriver,
    ControlLimits,
    CorruptFrame,
    DeviceGone,
    DriverError,
    ExposureHistory,
    Frame,
    FrameTimeout,
    UnsupportedControl,
    settle_s,
)
from .formats import BAYER, PixelFormatError, unpack


class CaptureLike(Protocol):
    def isOpened(self) -> bool: ...  # noqa: N802 - OpenCV's names
    def read(self) -> tuple[bool, Any]: ...
    def set(self, prop: int, value: float) -> bool: ...
    def get(self, prop: int) -> float: ...
    def release(self) -> None: ...


def opencv_capture(device: str) -> CaptureLike:
    import cv2

    return cv2.VideoCapture(device, cv2.CAP_V4L2)


# -- the ioctls (linux/videodev2.h) ------------------------------------------------------


def _ioc(direction: int, nr: int, size: int) -> int:
    return (direction << 30) | (size << 16) | (ord("V") << 8) | nr


_READ, _READWRITE = 2, 3
CAPABILITY = struct.Struct("=16s32s32sIII3I")  # struct v4l2_capability, 104 bytes
FMTDESC = struct.Struct("=III32sII3I")  # struct v4l2_fmtdesc, 64 bytes
QUERYCTRL = struct.Struct("=II32siiiiI2I")  # struct v4l2_queryctrl, 68 bytes
CONTROL = struct.Struct("=Ii")  # struct v4l2_control, 8 bytes
VIDIOC_QUERYCAP = _ioc(_READ, 0, CAPABILITY.size)
VIDIOC_ENUM_FMT = _ioc(_READWRITE, 2, FMTDESC.size)
VIDIOC_G_CTRL = _ioc(_READWRITE, 27, CONTROL.size)
VIDIOC_S_CTRL = _ioc(_READWRITE, 28, CONTROL.size)
VIDIOC_QUERYCTRL = _ioc(_READWRITE, 36, QUERYCTRL.size)
BUF_TYPE_VIDEO_CAPTURE = 1
CTRL_FLAG_DISABLED = 0x0001
CTRL_FLAG_GRABBED = 0x0002  # in use by another handle (streaming, a sequence of writes)
CTRL_FLAG_READ_ONLY = 0x0004
CTRL_FLAG_INACTIVE = 0x0010  # has no effect now, as exposure while an automatic mode runs
CTRL_FLAG_NEXT_CTRL = 0x80000000
CTRL_TYPES = {1: "integer", 2: "boolean", 3: "menu", 4: "button", 5: "integer64", 6: "class", 7: "string"}

# standard UVC controls (V4L2_CID_*) and The Imaging Source's 37U extension (usb37.json)
CID_AUTOGAIN = 0x00980912
CID_GAIN = 0x00980913
CID_EXPOSURE_AUTO = 0x009A0901
CID_EXPOSURE_ABSOLUTE = 0x009A0902
TIS_EXPOSURE_US = 0x0199E201
TIS_AUTO_SHUTTER = 0x0199E202
TIS_GAIN_CDB = 0x0199E204
TIS_GAIN_AUTO = 0x0199E205
TIS_TRIGGER_MODE = 0x0199E208
TIS_SOFTWARE_TRIGGER = 0x0199E209
EXPOSURE_AUTO = 0  # V4L2_EXPOSURE_AUTO
EXPOSURE_MANUAL = 1  # V4L2_EXPOSURE_MANUAL
EXPOSURE_APERTURE_PRIORITY = 3  # V4L2_EXPOSURE_APERTURE_PRIORITY: what UVC cameras offer as auto
#: Seconds between reads of exposure and gain while the camera's own automatic mode drives them.
AUTO_POLL_S = 0.25
#: The order settings are applied in at open: exposure and gain each switch their automatic
#: mode to manual, so ``auto_exposure`` comes after them.
SETTING_ORDER = ("pixel_format", "roi", "frame_rate", "exposure_us", "gain_db", "auto_exposure", "trigger")


def _cstr(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def fourcc_str(code: int) -> str:
    return struct.pack("<I", code).decode("latin-1")


def fourcc_code(text: str) -> int:
    return int(struct.unpack("<I", text.encode("latin-1"))[0])


@dataclasses.dataclass(frozen=True)
class ControlInfo:
    id: int
    name: str
    type: str
    minimum: int
    maximum: int
    step: int
    default: int
    flags: int

    @property
    def unit(self) -> str | None:
        """The unit the value counts in: from the name where the camera states it
        (``Exposure Time (us)``, ``Gain (dB/100)``), else from the V4L2 spec."""
        if self.id == CID_EXPOSURE_ABSOLUTE:
            return "100 us"
        m = re.search(r"\(([^()]+)\)\s*$", self.name)
        return m.group(1) if m else None


Ioctl = Callable[[int, int, bytearray], Any]


class V4L2Device:
    """A V4L2 node opened for its controls and formats (not for streaming, which OpenCV
    does: V4L2 lets several handles open one node). ``ioctl(fd, request, buffer)`` fills
    ``buffer`` in place or raises ``OSError``, as ``fcntl.ioctl`` does (the seam)."""

    def __init__(self, path: str, ioctl: Ioctl | None = None, fd: int | None = None) -> None:
        self.path = path
        self._ioctl: Ioctl = ioctl or fcntl.ioctl
        if fd is None and ioctl is None:
            try:
                fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
            except OSError as exc:
                raise DeviceGone(f"v4l2:{path}: cannot open: {exc.strerror}") from None
        self.fd = -1 if fd is None else fd

    def close(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)
        self.fd = -1

    def _call(self, request: int, packed: bytes) -> bytes:
        buf = bytearray(packed)
        self._ioctl(self.fd, request, buf)
        return bytes(buf)

    def capability(self) -> dict[str, str]:
        driver, card, bus, *_ = CAPABILITY.unpack(self._call(VIDIOC_QUERYCAP, bytes(CAPABILITY.size)))
        return {"driver": _cstr(driver), "card": _cstr(card), "bus": _cstr(bus)}

    def formats(self) -> list[tuple[str, str]]:
        """``(fourcc, description)`` of every capture format the device offers."""
        out = []
        for index in range(256):
            try:
                raw = self._call(
                    VIDIOC_ENUM_FMT, FMTDESC.pack(index, BUF_TYPE_VIDEO_CAPTURE, 0, b"", 0, 0, 0, 0, 0)
                )
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    break  # past the last format
                raise
            _, _, _, desc, code, *_ = FMTDESC.unpack(raw)
            out.append((fourcc_str(code), _cstr(desc)))
        return out

    def query(self, cid: int) -> ControlInfo:
        """One control's range and flags as they are now (``VIDIOC_QUERYCTRL`` by id)."""
        raw = self._call(VIDIOC_QUERYCTRL, QUERYCTRL.pack(cid, 0, b"", 0, 0, 0, 0, 0, 0, 0))
        cid, ctype, name, lo, hi, step, default, flags, *_ = QUERYCTRL.unpack(raw)
        return ControlInfo(cid, _cstr(name), CTRL_TYPES.get(ctype, str(ctype)), lo, hi, step, default, flags)

    def controls(self) -> list[ControlInfo]:
        """Every enabled control, by ``VIDIOC_QUERYCTRL`` with ``V4L2_CTRL_FLAG_NEXT_CTRL``."""
        out: list[ControlInfo] = []
        next_id = CTRL_FLAG_NEXT_CTRL
        for _ in range(4096):
            try:
                raw = self._call(VIDIOC_QUERYCTRL, QUERYCTRL.pack(next_id, 0, b"", 0, 0, 0, 0, 0, 0, 0))
            except OSError as exc:
                if exc.errno == errno.EINVAL:
                    break  # past the last control
                raise
            cid, ctype, name, lo, hi, step, default, flags, *_ = QUERYCTRL.unpack(raw)
            next_id = cid | CTRL_FLAG_NEXT_CTRL
            kind = CTRL_TYPES.get(ctype, str(ctype))
            if flags & CTRL_FLAG_DISABLED or kind == "class":
                continue
            out.append(ControlInfo(cid, _cstr(name), kind, lo, hi, step, default, flags))
        return out

    def get(self, cid: int) -> int:
        return int(CONTROL.unpack(self._call(VIDIOC_G_CTRL, CONTROL.pack(cid, 0)))[1])

    def set(self, cid: int, value: int) -> None:
        self._call(VIDIOC_S_CTRL, CONTROL.pack(cid, int(value)))


@dataclasses.dataclass(frozen=True)
class ControlMap:
    """Units of the standard UVC controls, used where the camera's own are not mapped."""

    exposure_unit_us: float = 100.0  # UVC exposure_absolute
    gain_units_per_db: float = 10.0  # device-defined: check ``fzascan devices`` on the camera
    auto_exposure_manual: float = 1.0  # V4L2_EXPOSURE_MANUAL through OpenCV


#: driver pixel format -> (V4L2 FOURCC, what :func:`drivers.formats.unpack` calls it)
FORMATS = {
    "Mono8": "GREY",
    "Mono16": "Y16 ",  # 12-bit data MSB-aligned in 16 bits on The Imaging Source cameras
    "Mono12": "Y12 ",  # 12-bit data LSB-aligned in 16 bits
    "BayerRG8": "RGGB",
    "BayerGR8": "GRBG",
    "BayerGB8": "GBRG",
    "BayerBG8": "BA81",
    "BayerRG16": "RG16",
    "BayerGR16": "GR16",
    "BayerGB16": "GB16",
    "BayerBG16": "BYR2",
}
FOURCC = FORMATS  # the name earlier versions used
#: FOURCCs OpenCV hands over as a (height, width) array; the rest come as raw bytes
_OPENCV_SHAPED = {"GREY": np.uint8, "Y16 ": np.uint16}
_SIXTEEN_BIT = {"Mono16", "BayerRG16", "BayerGR16", "BayerGB16", "BayerBG16"}


def list_devices() -> list[str]:
    return sorted(glob.glob("/dev/video*"))


def describe_device(node: str, device_factory: Callable[[str], V4L2Device] = V4L2Device) -> dict[str, Any]:
    """What ``fzascan devices`` prints for a node: card, formats, and every control with its
    real name, range, unit and the driver control it serves."""
    try:
        dev = device_factory(node)
    except DriverError as exc:
        return {"id": node, "error": str(exc)}
    try:
        serves = {
            TIS_EXPOSURE_US: "exposure_us",
            CID_EXPOSURE_ABSOLUTE: "exposure_us",
            TIS_GAIN_CDB: "gain_db",
            CID_GAIN: "gain_db",
            TIS_TRIGGER_MODE: "trigger",
            TIS_SOFTWARE_TRIGGER: "trigger",
        }
        controls = []
        for c in dev.controls():
            try:
                value: int | None = dev.get(c.id) if c.type not in ("button",) else None
            except OSError:
                value = None
            controls.append(
                {
                    "name": c.name,
                    "id": f"0x{c.id:08x}",
                    "type": c.type,
                    "min": c.minimum,
                    "max": c.maximum,
                    "step": c.step,
                    "default": c.default,
                    "value": value,
                    "unit": c.unit,
                    "control": serves.get(c.id),
                }
            )
        return {
            "id": node,
            **dev.capability(),
            "formats": [{"fourcc": f, "description": d} for f, d in dev.formats()],
            "controls": controls,
        }
    except OSError as exc:
        return {"id": node, "error": f"{exc.strerror or exc}"}
    finally:
        dev.close()


@dataclasses.dataclass(frozen=True)
class _Knob:
    """A device control behind a driver control: its id, driver units per device unit, and
    its automatic mode (id, manual value, automatic values to try in order)."""

    cid: int
    units: float
    auto: int | None
    manual: int
    automatic: tuple[int, ...]


def _num(x: float) -> str:
    return f"{x:.15g}"


class V4L2Driver(BaseDriver):
    """``pixel_format`` one of :data:`FORMATS`; ``msb_aligned`` for 16-bit formats carrying
    12-bit data in the top bits (The Imaging Source), shifted down by 4. ``auto_exposure``:
    ``off`` switches the camera's automatic exposure and gain to manual at open (the service
    controls them), ``continuous`` hands both to the camera, ``None`` leaves them as they are
    until exposure or gain is set."""

    controls = frozenset(
        {"exposure_us", "gain_db", "frame_rate", "pixel_format", "roi", "trigger", "auto_exposure"}
    )

    def __init__(
        self,
        device: str = "/dev/video0",
        *,
        pixel_format: str = "Mono16",
        msb_aligned: bool = True,
        control_map: ControlMap | None = None,
        capture_factory: Callable[[str], CaptureLike] = opencv_capture,
        device_factory: Callable[[str], V4L2Device] = V4L2Device,
        auto_exposure: AutoExposure | None = None,
    ) -> None:
        super().__init__(camera_id=f"v4l2:{device}")
        if pixel_format not in FORMATS:
            raise ValueError(f"V4L2 pixel format must be one of {', '.join(FORMATS)}, got {pixel_format!r}")
        if auto_exposure is not None and auto_exposure not in AUTO_EXPOSURE_MODES:
            raise ValueError(f"auto_exposure must be off, continuous or None, got {auto_exposure!r}")
        self.device = device
        self.pixel_format = pixel_format
        self.msb_aligned = msb_aligned
        self.map = control_map or ControlMap()
        self.capture_factory = capture_factory
        self.device_factory = device_factory
        self.cap: CaptureLike | None = None
        self.dev: V4L2Device | None = None
        self.ctrl: dict[int, ControlInfo] = {}
        self._settings: dict[str, Any] = {}
        if auto_exposure is not None:
            self._settings["auto_exposure"] = auto_exposure
        self._exposure = ExposureHistory()
        self._auto_on = False  # the camera's own loop drives exposure or gain
        self._next_poll_s = 0.0

    def _cv2(self) -> Any:
        import cv2

        return cv2

    def _open(self) -> None:
        cv2 = self._cv2()
        dev = self.device_factory(self.device)
        try:
            self.ctrl = {c.id: c for c in dev.controls()}
        except OSError as exc:
            dev.close()
            raise DeviceGone(f"{self.camera_id}: cannot query controls: {exc.strerror or exc}") from None
        cap = self.capture_factory(self.device)
        if not cap.isOpened():
            dev.close()
            raise DeviceGone(f"{self.camera_id}: cannot open the device")
        self.dev, self.cap = dev, cap
        # the order matters: with conversion on, OpenCV turns Y16 into 8-bit BGR
        cap.set(cv2.CAP_PROP_CONVERT_RGB, 0)
        if cap.get(cv2.CAP_PROP_CONVERT_RGB):
            raise DriverError(f"{self.camera_id}: OpenCV would not switch off its RGB conversion")
        self._set_format(self.pixel_format)
        for name in SETTING_ORDER:
            if name in self._settings:
                self._apply(name, self._settings[name])
        self._exposure.reset(*self._camera_exposure())
        self._auto_on = self._camera_auto_on()
        self._next_poll_s = 0.0

    def _set_format(self, pixel_format: str) -> None:
        cv2 = self._cv2()
        assert self.cap is not None
        code = fourcc_code(FORMATS[pixel_format])
        if not self.cap.set(cv2.CAP_PROP_FOURCC, code) or int(self.cap.get(cv2.CAP_PROP_FOURCC)) != code:
            offered = ", ".join(f for f, _ in self.dev.formats()) if self.dev else "?"
            raise UnsupportedControl(
                f"{self.camera_id}: the device refused {pixel_format} ({FORMATS[pixel_format]!r}); it offers {offered}"
            )
        self.pixel_format = pixel_format

    def _close(self) -> None:
        if self.cap is not None:
            self.cap.release()
        if self.dev is not None:
            self.dev.close()
        self.cap = None
        self.dev = None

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
        started = time.monotonic()
        pixels = self.convert(np.asarray(data))
        self.stats.unpacked_in(time.monotonic() - started)
        shifted = self.pixel_format == "Mono16" and self.msb_aligned
        timestamp_s = self._buffer_time(self.cap.get(cv2.CAP_PROP_POS_MSEC))
        exposure_us, gain_db = self._exposure_at(timestamp_s)
        return Frame(
            pixels=pixels,
            sequence=self.next_sequence(),
            timestamp_s=timestamp_s,
            camera_id=self.camera_id,
            pixel_format="Mono12" if shifted else self.pixel_format,
            exposure_us=exposure_us,
            gain_db=gain_db,
            sensor_binning=2 if self.pixel_format in BAYER else 1,
        )

    @staticmethod
    def _buffer_time(stamp_ms: float) -> float:
        """The frame's time on the monotonic clock: the kernel's buffer timestamp, which OpenCV
        reports in ms (uvcvideo stamps buffers on the monotonic clock), taken when plausible,
        else now."""
        now = time.monotonic()
        stamp_s = stamp_ms / 1e3 if math.isfinite(stamp_ms) else 0.0
        return stamp_s if stamp_s > 0 and 0.0 <= now - stamp_s < 10.0 else now

    def _exposure_at(self, timestamp_s: float) -> tuple[float | None, float | None]:
        """The exposure and gain of a frame of time ``timestamp_s``; while the camera's own
        loop drives them, re-read from the device at most every ``AUTO_POLL_S``."""
        if self._auto_on:
            now = time.monotonic()
            if now >= self._next_poll_s:
                self._next_poll_s = now + AUTO_POLL_S
                exposure_us, gain_db = self._camera_exposure()
                self._exposure.change(from_s=now, exposure_us=exposure_us, gain_db=gain_db)
        return self._exposure.at(timestamp_s)

    def convert(self, data: np.ndarray) -> np.ndarray:
        """What OpenCV hands back, as a 2-D integer frame: ``GREY``/``Y16`` as a
        ``(height, width)`` array of their own depth, every other format as raw bytes
        unpacked with the frame size the device reports. An 8-bit frame for a 16-bit format
        means a conversion happened somewhere, and is refused."""
        fourcc = FORMATS[self.pixel_format]
        if data.ndim == 3 and data.shape[2] == 1:
            data = data[:, :, 0]
        if fourcc in _OPENCV_SHAPED and data.ndim == 2 and data.shape[0] > 1:
            if data.dtype != _OPENCV_SHAPED[fourcc]:
                raise CorruptFrame(
                    f"{self.camera_id}: {self.pixel_format} arrived as {data.dtype} (converted?): "
                    "refusing to scan reduced data"
                )
            pixels = data
        elif data.ndim == 3:
            raise CorruptFrame(
                f"{self.camera_id}: a {data.shape[2]}-channel frame arrived: RGB conversion is on"
            )
        else:
            cv2 = self._cv2()
            assert self.cap is not None
            width = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
            height = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
            try:
                pixels = unpack(
                    data.reshape(-1).view(np.uint8),
                    width=width,
                    height=height,
                    pixel_format=self.pixel_format,
                )
            except PixelFormatError as exc:
                raise CorruptFrame(f"{self.camera_id}: {exc}") from None
        if self.msb_aligned and self.pixel_format in _SIXTEEN_BIT:
            pixels = pixels >> 4
        return np.ascontiguousarray(pixels)

    # -- controls ------------------------------------------------------------------------
    def supported_controls(self) -> frozenset[str]:
        if self.dev is None:
            return self.controls
        out = set(self.controls)
        if not {TIS_EXPOSURE_US, CID_EXPOSURE_ABSOLUTE} & self.ctrl.keys():
            out.discard("exposure_us")
        if not {TIS_GAIN_CDB, CID_GAIN} & self.ctrl.keys():
            out.discard("gain_db")
        if TIS_TRIGGER_MODE not in self.ctrl:
            out.discard("trigger")
        knobs = (self._knob(n) for n in ("exposure_us", "gain_db"))
        if not any(k is not None and k.auto is not None for k in knobs):
            out.discard("auto_exposure")
        return frozenset(out)

    def _knob(self, name: str) -> _Knob | None:
        """The device control behind ``exposure_us`` or ``gain_db`` (the 37U's own where
        mapped, else the standard UVC one), with its automatic mode where the device has one."""
        ctrl = self.ctrl
        if name == "exposure_us":
            if TIS_EXPOSURE_US in ctrl:  # microseconds
                return _Knob(TIS_EXPOSURE_US, 1.0, self._has(TIS_AUTO_SHUTTER), 0, (1,))
            if CID_EXPOSURE_ABSOLUTE in ctrl:
                auto = self._has(CID_EXPOSURE_AUTO)
                modes = (EXPOSURE_APERTURE_PRIORITY, EXPOSURE_AUTO)
                return _Knob(CID_EXPOSURE_ABSOLUTE, self.map.exposure_unit_us, auto, EXPOSURE_MANUAL, modes)
        if name == "gain_db":
            if TIS_GAIN_CDB in ctrl:  # hundredths of a dB
                return _Knob(TIS_GAIN_CDB, 0.01, self._has(TIS_GAIN_AUTO), 0, (1,))
            if CID_GAIN in ctrl:
                return _Knob(CID_GAIN, 1.0 / self.map.gain_units_per_db, self._has(CID_AUTOGAIN), 0, (1,))
        return None

    def _has(self, cid: int) -> int | None:
        return cid if cid in self.ctrl else None

    def _get_control(self, name: str) -> Any:
        if self.cap is None or self.dev is None:
            raise DriverError(f"{self.camera_id}: open the driver first")
        dev = self.dev
        if name == "exposure_us":
            if TIS_EXPOSURE_US in self.ctrl:
                return float(dev.get(TIS_EXPOSURE_US))
            return dev.get(CID_EXPOSURE_ABSOLUTE) * self.map.exposure_unit_us
        if name == "gain_db":
            if TIS_GAIN_CDB in self.ctrl:
                return dev.get(TIS_GAIN_CDB) / 100.0
            return dev.get(CID_GAIN) / self.map.gain_units_per_db
        if name == "trigger":
            return self._settings.get("trigger", "on" if dev.get(TIS_TRIGGER_MODE) else "off")
        if name == "frame_rate":
            return self.cap.get(self._cv2().CAP_PROP_FPS)
        if name == "auto_exposure":
            return "continuous" if self._camera_auto_on() else "off"
        if name == "pixel_format":
            return self.pixel_format
        if name in self._settings:
            return self._settings[name]
        raise UnsupportedControl(f"{self.camera_id}: {name!r} cannot be read back")

    def _set_control(self, name: str, value: Any) -> None:
        if self.cap is None:
            raise DriverError(f"{self.camera_id}: open the driver first")
        if name in ("exposure_us", "gain_db") and self._auto_driven(name):
            raise UnsupportedControl(
                f"{self.camera_id}: {name} = {value!r} refused: the camera's own automatic mode drives it "
                "(auto_exposure is continuous; set auto_exposure to off first)"
            )
        self._apply(name, value)
        self._settings[name] = value
        if name in ("exposure_us", "gain_db", "auto_exposure"):
            self._exposure_changed()

    def _auto_driven(self, name: str) -> bool:
        """Whether ``auto_exposure`` is continuous and ``name`` has an automatic mode."""
        knob = self._knob(name)
        return (
            self._settings.get("auto_exposure") == "continuous" and knob is not None and knob.auto is not None
        )

    def _camera_exposure(self) -> tuple[float | None, float | None]:
        """What the device reports for exposure and gain, in the driver's units."""
        out: list[float | None] = []
        for name in ("exposure_us", "gain_db"):
            knob = self._knob(name)
            try:
                out.append(None if knob is None or self.dev is None else self.dev.get(knob.cid) * knob.units)
            except OSError:
                out.append(None)
        return out[0], out[1]

    def _camera_auto_on(self) -> bool:
        """Whether the automatic mode of exposure or gain is anything but manual."""
        for name in ("exposure_us", "gain_db"):
            knob = self._knob(name)
            if knob is None or knob.auto is None or self.dev is None:
                continue
            try:
                if self.dev.get(knob.auto) != knob.manual:
                    return True
            except OSError:
                pass
        return False

    def _exposure_changed(self) -> None:
        """Note the values now in force (as the device reports them): for every frame when
        nothing streams, else for the frames stamped once the change has settled."""
        exposure_us, gain_db = self._camera_exposure()
        self._auto_on = self._camera_auto_on()
        if not self.running:
            self._exposure.reset(exposure_us, gain_db)
            return
        assert self.cap is not None
        frame_rate = self.cap.get(self._cv2().CAP_PROP_FPS)
        old_exposure_us, _ = self._exposure.latest
        wait_s = settle_s(old_exposure_us=old_exposure_us, new_exposure_us=exposure_us, frame_rate=frame_rate)
        self._exposure.change(from_s=time.monotonic() + wait_s, exposure_us=exposure_us, gain_db=gain_db)

    def _fresh(self, cid: int) -> ControlInfo:
        """A control's range and flags now (the ones found at open if the query fails)."""
        assert self.dev is not None
        try:
            return self.dev.query(cid)
        except OSError:
            return self.ctrl[cid]

    def _control_limits(self, name: str) -> ControlLimits:
        """Exposure and gain: the device control's range in the driver's units, writable
        unless read-only, grabbed, inactive for an automatic mode the driver does not switch
        off, or driven by the camera while ``auto_exposure`` is continuous."""
        knob = self._knob(name) if self.dev is not None else None
        if knob is None:
            return ControlLimits()
        info = self._fresh(knob.cid)
        writable = self._refusal(knob, info) is None and not self._auto_driven(name)
        return ControlLimits(info.minimum * knob.units, info.maximum * knob.units, writable)

    @staticmethod
    def _refusal(knob: _Knob, info: ControlInfo) -> str | None:
        """Why the device would not take a value for this control now, or ``None``."""
        if info.flags & CTRL_FLAG_READ_ONLY:
            return "read-only"
        if info.flags & CTRL_FLAG_GRABBED:
            return "grabbed by another user of the device"
        if info.flags & CTRL_FLAG_INACTIVE and knob.auto is None:
            return "inactive"
        return None  # inactive for its automatic mode: switched to manual before the write

    def _set_knob(self, name: str, value: float) -> None:
        """Exposure or gain in the driver's units: checked against the range and flags the
        device reports now, the automatic mode switched to manual first."""
        knob = self._knob(name)
        if knob is None:
            raise UnsupportedControl(f"{self.camera_id}: the device has no control for {name}")
        info = self._fresh(knob.cid)
        lo, hi = info.minimum * knob.units, info.maximum * knob.units
        unit = f" ({info.unit})" if info.unit else ""
        device_range = f"{info.name!r} must be in [{info.minimum}, {info.maximum}]{unit}"
        raw = round(value / knob.units)
        if not info.minimum <= raw <= info.maximum:
            raise UnsupportedControl(
                f"{self.camera_id}: {name} must be in [{_num(lo)}, {_num(hi)}], got {_num(value)} "
                f"({device_range}, got {raw})"
            )
        why = self._refusal(knob, info)
        if why is not None:
            raise UnsupportedControl(
                f"{self.camera_id}: {name} is {why}: refused {_num(value)} (range [{_num(lo)}, {_num(hi)}], {device_range})"
            )
        self._write(knob.cid, raw, auto_off=knob.auto, manual=knob.manual)

    def _set_auto(self, mode: Any) -> None:
        """The automatic modes of exposure and gain, manual (``off``) or the camera's own."""
        if mode not in AUTO_EXPOSURE_MODES:
            raise UnsupportedControl(
                f"{self.camera_id}: auto_exposure must be off or continuous, got {mode!r}"
            )
        assert self.dev is not None
        knobs = [
            k
            for k in (self._knob("exposure_us"), self._knob("gain_db"))
            if k is not None and k.auto is not None
        ]
        if not knobs:
            raise UnsupportedControl(f"{self.camera_id}: the device has no automatic exposure or gain")
        for knob in knobs:
            assert knob.auto is not None
            values = (knob.manual,) if mode == "off" else knob.automatic
            for i, v in enumerate(values):
                try:
                    self.dev.set(knob.auto, v)
                    break
                except OSError as exc:
                    if i + 1 == len(values):  # the menu may lack a mode: try the next
                        name = self.ctrl[knob.auto].name
                        raise UnsupportedControl(
                            f"{self.camera_id}: the device refused {name!r} = {v} for auto_exposure {mode}: {exc}"
                        ) from None

    def software_trigger(self) -> None:
        """One frame, with ``trigger`` set to ``software`` (the 37U's ``Software Trigger``)."""
        self._write(TIS_SOFTWARE_TRIGGER, 1)

    def _checked(self, cid: int, value: float) -> int:
        """The raw value for a device control, within its range (a clear error names the
        control, its range and unit instead of the kernel's ERANGE)."""
        info = self.ctrl.get(cid)
        if info is None or self.dev is None:
            raise UnsupportedControl(f"{self.camera_id}: the device has no control 0x{cid:08x}")
        raw = round(value)
        if not info.minimum <= raw <= info.maximum:
            unit = f" ({info.unit})" if info.unit else ""
            raise UnsupportedControl(
                f"{self.camera_id}: {info.name!r} must be in [{info.minimum}, {info.maximum}]{unit}, got {raw}"
            )
        return raw

    def _write(self, cid: int, value: float, *, auto_off: int | None = None, manual: int = 0) -> None:
        """Set a control (checked first), switching its automatic mode ``auto_off`` to
        ``manual`` before, where the device has one."""
        raw = self._checked(cid, value)
        assert self.dev is not None
        try:
            if auto_off is not None and auto_off in self.ctrl:
                self.dev.set(auto_off, manual)
            self.dev.set(cid, raw)
        except OSError as exc:
            name = self.ctrl[cid].name
            raise UnsupportedControl(
                f"{self.camera_id}: the device refused {name!r} = {raw}: {exc}"
            ) from None

    def _apply(self, name: str, value: Any) -> None:
        cv2 = self._cv2()
        assert self.cap is not None
        if name == "pixel_format":
            if value not in FORMATS:
                raise UnsupportedControl(
                    f"{self.camera_id}: pixel format must be one of {', '.join(FORMATS)}"
                )
            self._set_format(value)
            return
        if name == "roi":
            x, y, w, h = (int(v) for v in value)
            if x or y:
                raise UnsupportedControl(f"{self.camera_id}: V4L2 sets a frame size, not an offset")
            if not (self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, w) and self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, h)):
                raise UnsupportedControl(f"{self.camera_id}: the device refused a {w} x {h} frame")
            return
        if name == "trigger":
            if value not in ("off", "software", "hardware"):
                raise UnsupportedControl(
                    f"{self.camera_id}: trigger must be off, software or hardware, got {value!r}"
                )
            self._write(TIS_TRIGGER_MODE, 0 if value == "off" else 1)
            return
        if name == "auto_exposure":
            self._set_auto(value)
            return
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise UnsupportedControl(f"{self.camera_id}: {name} must be a number, got {value!r}") from None
        if not (math.isfinite(v) and v >= 0):
            raise UnsupportedControl(f"{self.camera_id}: {name} must be a number >= 0, got {value!r}")
        if name in ("exposure_us", "gain_db"):
            self._set_knob(name, v)
        elif not self.cap.set(cv2.CAP_PROP_FPS, v):
            raise UnsupportedControl(f"{self.camera_id}: the device refused {name} = {value!r}")


__all__ = ["FORMATS", "ControlInfo", "ControlMap", "V4L2Device", "V4L2Driver", "describe_device"]
