"""GenICam cameras (USB3 Vision, GigE Vision) through Aravis 0.8 and PyGObject.

Network safety: Aravis's device discovery broadcasts on every interface when the device
list is updated or an unknown id is opened. This driver therefore disables the GigE Vision
interface unless asked (``allow_gige=True``), which a caller should only do for a real GigE
camera, or inside a network namespace of its own as the tests do.

Feature names differ between cameras (``ExposureTime`` vs ``ExposureTimeAbs``, ``Gain`` vs
``GainRaw``), so the controls go through ``ArvCamera``'s own methods wherever it has them.
Frames are copied out of the stream's buffers, which go straight back to the stream.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

from .base import BaseDriver, CorruptFrame, DeviceGone, DriverError, Frame, FrameTimeout, UnsupportedControl
from .formats import PixelFormatError, canonical, packed_row_bytes, unpack

#: PFNC codes of the pixel formats :mod:`drivers.formats` unpacks.
PFNC = {
    0x01080001: "Mono8",
    0x01100003: "Mono10",
    0x01100005: "Mono12",
    0x01100007: "Mono16",
    0x010C0006: "Mono12Packed",
    0x010C0047: "Mono12p",
    0x01080008: "BayerGR8",
    0x01080009: "BayerRG8",
    0x0108000A: "BayerGB8",
    0x0108000B: "BayerBG8",
    0x0110002E: "BayerGR16",
    0x0110002F: "BayerRG16",
    0x01100030: "BayerGB16",
    0x01100031: "BayerBG16",
}


def load_aravis(allow_gige: bool = False, fake: bool = False) -> Any:
    """Import Aravis 0.8 through gi, with GigE Vision discovery off unless allowed."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as exc:
        raise DriverError(
            f"Aravis 0.8 is not available (install gir1.2-aravis-0.8 and PyGObject, see the README): {exc}"
        ) from None
    if not allow_gige:
        Aravis.disable_interface("GigEVision")
    if fake:
        Aravis.enable_interface("Fake")
    return Aravis


def list_devices(allow_gige: bool = False, fake: bool = False) -> list[dict[str, str]]:
    aravis = load_aravis(allow_gige, fake)
    aravis.update_device_list()
    out = []
    for i in range(aravis.get_n_devices()):
        out.append(
            {
                "id": aravis.get_device_id(i) or "",
                "vendor": aravis.get_device_vendor(i) or "",
                "model": aravis.get_device_model(i) or "",
                "protocol": aravis.get_device_protocol(i) or "",
            }
        )
    return out


class AravisDriver(BaseDriver):
    controls = frozenset({"exposure_us", "gain_db", "black_level", "frame_rate", "roi", "pixel_format"})
    gone_after_timeouts = 3

    def __init__(self, device_id: str | None = None, buffers: int = 4, allow_gige: bool = False) -> None:
        super().__init__(camera_id=device_id or "aravis:first")
        if buffers < 2:
            raise ValueError("the stream needs at least 2 buffers")
        self.device_id = device_id
        self.buffers = buffers
        self.allow_gige = allow_gige
        self.fake = bool(device_id and device_id.startswith("Fake_"))
        self.cam: Any = None
        self.stream: Any = None
        self._lost = threading.Event()
        self._settings: dict[str, Any] = {}

    # -- device --------------------------------------------------------------------------
    def _open(self) -> None:
        aravis = load_aravis(self.allow_gige, self.fake)
        self._aravis = aravis
        from gi.repository import GLib

        try:
            self.cam = aravis.Camera.new(self.device_id)
        except GLib.Error as exc:
            raise DeviceGone(f"{self.camera_id}: cannot open camera: {exc.message}") from None
        self._lost.clear()
        self.cam.get_device().connect("control-lost", lambda *_: self._lost.set())
        if self.device_id is None:
            self.camera_id = f"{self.cam.get_vendor_name()}-{self.cam.get_model_name()}-{self.cam.get_device_serial_number()}"
        for name, value in self._settings.items():  # a reopened camera gets its settings back
            self._apply(name, value)

    def _close(self) -> None:
        self.stream = None
        self.cam = None

    def _start(self) -> None:
        from gi.repository import GLib

        aravis = self._aravis
        try:
            self.stream = self.cam.create_stream(None, None)
            payload = self.cam.get_payload()
            for _ in range(self.buffers):
                self.stream.push_buffer(aravis.Buffer.new_allocate(payload))
            self.cam.set_acquisition_mode(aravis.AcquisitionMode.CONTINUOUS)
            self.cam.start_acquisition()
        except GLib.Error as exc:
            raise DeviceGone(f"{self.camera_id}: cannot start acquisition: {exc.message}") from None

    def _stop(self) -> None:
        from gi.repository import GLib

        if self.cam is not None:
            try:
                self.cam.stop_acquisition()
            except GLib.Error:
                pass  # a camera that is gone is stopped
        self.stream = None

    def _read(self, deadline: float) -> Frame:
        if self._lost.is_set() or self.cam is None:
            raise DeviceGone(f"{self.camera_id}: camera control lost")
        while True:
            remaining = deadline - time.monotonic()
            buf = self.stream.timeout_pop_buffer(max(0, int(remaining * 1e6)))
            if buf is None:
                if self._lost.is_set():
                    raise DeviceGone(f"{self.camera_id}: camera control lost")
                raise FrameTimeout(f"{self.camera_id}: no frame within the timeout")
            try:
                status = buf.get_status()
                if status != self._aravis.BufferStatus.SUCCESS:
                    raise CorruptFrame(
                        f"{self.camera_id}: buffer {buf.get_frame_id()} incomplete ({status.value_nick})"
                    )
                fmt = PFNC.get(buf.get_image_pixel_format())
                if fmt is None:
                    raise CorruptFrame(
                        f"{self.camera_id}: unsupported pixel format 0x{buf.get_image_pixel_format():08x}"
                    )
                width, height = buf.get_image_width(), buf.get_image_height()
                padding = buf.get_image_padding()
                x_pad = padding[0] if isinstance(padding, tuple) else padding.x_padding
                data = buf.get_data()
                try:
                    stride = packed_row_bytes(fmt, width) + int(x_pad)  # x padding: bytes after each line
                    pixels = unpack(data, width, height, fmt, stride_bytes=stride)
                except PixelFormatError as exc:
                    raise CorruptFrame(f"{self.camera_id}: {exc}") from None
            finally:
                self.stream.push_buffer(buf)
            return Frame(
                pixels=pixels,
                sequence=self.next_sequence(),
                timestamp_s=time.monotonic(),
                camera_id=self.camera_id,
                pixel_format=fmt,
                exposure_us=self._settings.get("exposure_us"),
                gain_db=self._settings.get("gain_db"),
            )

    # -- controls ------------------------------------------------------------------------
    def supported_controls(self) -> frozenset[str]:
        if self.cam is None:
            return self.controls
        out = set(self.controls)
        if not self.cam.is_exposure_time_available():
            out.discard("exposure_us")
        if not self.cam.is_gain_available():
            out.discard("gain_db")
        if not self.cam.is_frame_rate_available():
            out.discard("frame_rate")
        if not self.cam.is_feature_available("BlackLevel"):
            out.discard("black_level")
        return frozenset(out)

    def _require_open(self) -> None:
        if self.cam is None:
            raise DriverError(f"{self.camera_id}: open the driver first")

    def _get_control(self, name: str) -> Any:
        self._require_open()
        cam = self.cam
        if name == "exposure_us":
            return cam.get_exposure_time()
        if name == "gain_db":
            return cam.get_gain()
        if name == "frame_rate":
            return cam.get_frame_rate()
        if name == "black_level":
            return cam.get_float("BlackLevel")
        if name == "roi":
            r = cam.get_region()
            return (r.x, r.y, r.width, r.height) if hasattr(r, "x") else tuple(r)
        return cam.get_pixel_format_as_string()

    def _set_control(self, name: str, value: Any) -> None:
        self._require_open()
        self._apply(name, value)
        self._settings[name] = value

    def _apply(self, name: str, value: Any) -> None:
        from gi.repository import GLib

        cam = self.cam
        try:
            if name in ("exposure_us", "gain_db", "frame_rate", "black_level"):
                v = float(value)
                bounds = {
                    "exposure_us": cam.get_exposure_time_bounds,
                    "gain_db": cam.get_gain_bounds,
                    "frame_rate": cam.get_frame_rate_bounds,
                }.get(name)
                if bounds is not None:
                    b = bounds()
                    lo, hi = (b.min, b.max) if hasattr(b, "min") else b
                    if not (math.isfinite(v) and lo <= v <= hi):
                        raise UnsupportedControl(
                            f"{self.camera_id}: {name} must be in [{lo}, {hi}], got {value!r}"
                        )
                {
                    "exposure_us": cam.set_exposure_time,
                    "gain_db": cam.set_gain,
                    "frame_rate": cam.set_frame_rate,
                    "black_level": lambda x: cam.set_float("BlackLevel", x),
                }[name](v)
            elif name == "roi":
                x, y, w, h = (int(v) for v in value)
                cam.set_region(x, y, w, h)
            elif name == "pixel_format":
                fmt = canonical(str(value))
                if fmt not in cam.dup_available_pixel_formats_as_strings():
                    raise UnsupportedControl(f"{self.camera_id}: the camera has no pixel format {fmt}")
                cam.set_pixel_format_from_string(fmt)
        except GLib.Error as exc:
            raise UnsupportedControl(f"{self.camera_id}: cannot set {name}: {exc.message}") from None
        except (TypeError, ValueError, PixelFormatError) as exc:
            raise UnsupportedControl(f"{self.camera_id}: bad value for {name}: {exc}") from None
