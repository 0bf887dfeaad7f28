"""GenICam cameras (USB3 Vision, GigE Vision) through Aravis 0.8 and PyGObject.

Network safety: Aravis's device discovery broadcasts on every interface when the device
list is updated or an unknown id is opened. This driver therefore disables the GigE Vision
interface unless asked (``allow_gige=True``), which a caller should only do for a real GigE
camera, or inside a network namespace of its own as the tests do.

Feature names differ between cameras (``ExposureTime`` vs ``ExposureTimeAbs``, ``Gain`` vs
``GainRaw``), so the controls go through ``ArvCamera``'s own methods wherever it has them.

What a USB3 Vision camera such as the DFM 37UX178 needs on Debian 12's Aravis 0.8.26 (see
deploy/README.md for the kernel and udev side):

- **Link speed.** A full frame at 30-60 fps needs SuperSpeed; on a USB 2 link (480 Mbit/s)
  payloads arrive short (``SIZE_MISMATCH``). The link speed is read from sysfs at open
  (``link_speed_probe``, a seam) and a slower link is refused or warned about
  (``link_policy``).
- **Settings before streaming.** Binning, pixel format, region and rate change the payload,
  so they are applied at open in that order, and a change while streaming stops the stream,
  applies it and restarts with buffers of the new size.
- **Asynchronous USB transfers** became Aravis's default only in 0.8.28: set here
  (``uv_set_usb_mode``) wherever the device is a USB3 Vision one.
- **Buffers.** At least 8 in flight; each goes back to the stream the moment its frame is
  unpacked (one copy, :mod:`drivers.formats`), since a stream left without buffers
  underruns and then times out. Buffers that did not arrive whole are counted (incomplete,
  failed) and dropped, never delivered.
- **Timestamps** are the host's: The Imaging Source's cameras count device time in
  microseconds where GenICam says nanoseconds, so a frame's time is its buffer's arrival on
  the host (Aravis's system timestamp) on the monotonic clock.
- **Reconnect.** Unplugging or losing control (``control-lost``) marks the camera gone; reads
  reopen it with backoff and restore every setting.
- **Throughput cap** (``DeviceLinkThroughputLimit``), for a camera sharing a controller.

Exposure and gain for an exposure controller: :meth:`AravisDriver.control_limits` gives each
one's bounds (the camera's own) and whether it can be written now (the feature's access mode,
its lock, and the automatic mode). Setting exposure or gain switches the camera's own
``ExposureAuto`` / ``GainAuto`` off first; the ``auto_exposure`` control (and constructor
option) switches both off, or to ``Continuous`` when the camera is to drive them itself, and
while it is continuous the driver refuses to set them. Each frame carries the exposure and gain
it was exposed with, as far as the host can tell (:class:`~.base.ExposureHistory`): the values
the camera reports back after a change, from the first frame to arrive a settling time
(:func:`~.base.settle_s`) after the change; frames that arrived before a change always carry
the values before it, frames in the settling time the old values too (so a frame exposed with
the new values just after the change may carry the old ones), and while the camera's own
automatic mode drives them the values are re-read from the camera at most every
``AUTO_POLL_S``, so a frame may carry values a poll old.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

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
from .formats import BAYER, PixelFormatError, canonical, packed_row_bytes, unpack
from .usb import SUPERSPEED_MBPS, link_speed_mbps, speed_name

log = logging.getLogger("fzascan.drivers.aravis")

#: At least this many buffers in flight (Aravis itself keeps 8 USB transfers of 1 MiB queued).
MIN_BUFFERS = 8
#: The order settings are applied in: each bounds the ones after it (binning the region,
#: format and region the payload and so the rate).
SETTING_ORDER = (
    "binning",
    "pixel_format",
    "roi",
    "frame_rate",
    "exposure_us",
    "gain_db",
    "auto_exposure",  # after exposure and gain, each of which switches the automatic mode off
    "black_level",
    "throughput_limit_bps",
    "trigger",
)
#: Settings that change the payload: applied with the stream stopped.
PAYLOAD_SETTINGS = frozenset({"binning", "pixel_format", "roi"})
#: Buffer statuses that mean data went missing on the way; the others not listed as success
#: mean the buffer was given up (aborted, cleared, unknown).
INCOMPLETE_STATUSES = frozenset({"timeout", "missing-packets", "wrong-packet-id", "size-mismatch", "filling"})
#: The numeric controls with bounds, and the GenICam features that may carry each (the first
#: one the camera has), whose access mode and lock say whether it can be written.
FEATURES = {
    "exposure_us": ("ExposureTime", "ExposureTimeAbs"),
    "gain_db": ("Gain", "GainAbs", "GainRaw"),
    "frame_rate": ("AcquisitionFrameRate", "AcquisitionFrameRateAbs"),
    "black_level": ("BlackLevel",),
}
#: Seconds between reads of exposure and gain while the camera's own automatic mode drives them.
AUTO_POLL_S = 0.25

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
                "serial": aravis.get_device_serial_nbr(i) or "",
                "protocol": aravis.get_device_protocol(i) or "",
            }
        )
    return out


class LinkTooSlow(DriverError):
    """The camera's USB link is slower than SuperSpeed (and the policy says refuse)."""


def check_link(camera_id: str, mbps: float | None, policy: str) -> str | None:
    """A warning when the link is slower than SuperSpeed (:class:`LinkTooSlow` under the
    ``refuse`` policy); ``None`` when it is fast enough or there is no USB link."""
    if mbps is None or mbps >= SUPERSPEED_MBPS or policy == "off":
        return None
    message = (
        f"{camera_id}: USB link is {speed_name(mbps)} ({mbps:g} Mbit/s); the camera needs SuperSpeed "
        f"({SUPERSPEED_MBPS:g} Mbit/s) for full frames: plug it into a USB 3 port (blue) with a USB 3 cable, "
        "without a USB 2 hub between"
    )
    if policy == "refuse":
        raise LinkTooSlow(message)
    return message


class AravisDriver(BaseDriver):
    """A GenICam camera by Aravis id (``device_id``) or serial number (``serial``).

    ``pixel_format``, ``roi``, ``binning``, ``frame_rate``, ``exposure_us``, ``gain_db`` and
    ``throughput_limit_bps`` given here are applied at open, before any streaming.
    ``auto_exposure``: ``off`` switches the camera's ``ExposureAuto`` and ``GainAuto`` off at
    open (the service controls exposure and gain), ``continuous`` hands both to the camera
    (``exposure_us`` / ``gain_db`` given as well are its starting point), ``None`` leaves them
    as the camera has them until exposure or gain is set.
    ``fake=True`` lets a serial number find Aravis's fake camera (serial ``1``).
    ``link_policy``: ``refuse`` (default) or ``warn`` on a USB link slower than SuperSpeed,
    ``off`` to skip the check. ``link_speed_probe(protocol, serial)`` gives the link speed in
    Mbit/s (``None``: not on USB); ``camera_factory(device_id)`` opens the camera. Both are
    seams for tests: the fake camera has no USB link.
    """

    controls = frozenset(
        {
            "exposure_us",
            "gain_db",
            "black_level",
            "frame_rate",
            "roi",
            "pixel_format",
            "binning",
            "throughput_limit_bps",
            "trigger",
            "auto_exposure",
        }
    )
    gone_after_timeouts = 3

    def __init__(
        self,
        device_id: str | None = None,
        buffers: int = MIN_BUFFERS,
        allow_gige: bool = False,
        *,
        serial: str | None = None,
        fake: bool = False,
        pixel_format: str | None = None,
        roi: tuple[int, int, int, int] | None = None,
        binning: tuple[int, int] | None = None,
        frame_rate: float | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        throughput_limit_bps: int | None = None,
        auto_exposure: AutoExposure | None = None,
        link_policy: str = "refuse",
        link_speed_probe: Callable[[str, str], float | None] = link_speed_mbps,
        camera_factory: Callable[[str | None], Any] | None = None,
    ) -> None:
        if device_id and serial:
            raise ValueError("give a device id or a serial number, not both")
        super().__init__(camera_id=device_id or (f"aravis:serial:{serial}" if serial else "aravis:first"))
        if buffers < MIN_BUFFERS:
            raise ValueError(f"the stream needs at least {MIN_BUFFERS} buffers, got {buffers}")
        if link_policy not in ("refuse", "warn", "off"):
            raise ValueError(f"link_policy must be refuse, warn or off, got {link_policy!r}")
        if auto_exposure is not None and auto_exposure not in AUTO_EXPOSURE_MODES:
            raise ValueError(f"auto_exposure must be off, continuous or None, got {auto_exposure!r}")
        self.device_id = device_id
        self.serial = serial
        self.buffers = buffers
        self.allow_gige = allow_gige
        self.fake = fake or bool(device_id and device_id.startswith("Fake_"))
        self.link_policy = link_policy
        self.link_speed_probe = link_speed_probe
        self.camera_factory = camera_factory
        self.link_warning: str | None = None
        self.usb_mode: str | None = None
        self.cam: Any = None
        self.stream: Any = None
        self.protocol = ""
        self._lost = threading.Event()
        self._underruns_before = 0  # from streams already closed
        self._settings: dict[str, Any] = {}
        self._exposure = ExposureHistory()
        self._auto_on = False  # the camera's own loop drives exposure or gain
        self._next_poll_s = 0.0
        initial = {
            "binning": binning,
            "pixel_format": pixel_format,
            "roi": roi,
            "frame_rate": frame_rate,
            "exposure_us": exposure_us,
            "gain_db": gain_db,
            "throughput_limit_bps": throughput_limit_bps,
            "auto_exposure": auto_exposure,
        }
        self._settings.update({k: v for k, v in initial.items() if v is not None})

    # -- device --------------------------------------------------------------------------
    def _resolve(self, aravis: Any) -> tuple[str | None, str, str]:
        """(device id to open, protocol, serial) for the configured id or serial number."""
        aravis.update_device_list()
        for i in range(aravis.get_n_devices()):
            dev_id = aravis.get_device_id(i)
            dev_serial = aravis.get_device_serial_nbr(i) or ""
            # Aravis opens a camera by its id, physical id or address as well
            names = {dev_id, aravis.get_device_physical_id(i), aravis.get_device_address(i)}
            if (self.serial is not None and dev_serial == self.serial) or (
                self.serial is None and (self.device_id is None or self.device_id in names)
            ):
                return dev_id, aravis.get_device_protocol(i) or "", dev_serial
        if self.serial is not None:
            raise DeviceGone(
                f"{self.camera_id}: no camera with serial number {self.serial} (fzascan devices lists them)"
            )
        return self.device_id, "", ""

    def _open(self) -> None:
        aravis = load_aravis(self.allow_gige, self.fake)
        self._aravis = aravis
        from gi.repository import GLib

        device_id, self.protocol, serial = self._resolve(aravis)
        if self.serial is not None and device_id:
            self.camera_id = device_id
        self.stats.link_mbps = self.link_speed_probe(self.protocol, serial)
        self.link_warning = check_link(self.camera_id, self.stats.link_mbps, self.link_policy)
        if self.link_warning:
            log.warning("%s", self.link_warning)
            self.stats.last_error = self.link_warning
        try:
            self.cam = (self.camera_factory or aravis.Camera.new)(device_id)
        except GLib.Error as exc:
            raise DeviceGone(f"{self.camera_id}: cannot open camera: {exc.message}") from None
        self._lost.clear()
        self.cam.get_device().connect("control-lost", lambda *_: self._lost.set())
        if self.device_id is None and self.serial is None:
            self.camera_id = f"{self.cam.get_vendor_name()}-{self.cam.get_model_name()}-{self.cam.get_device_serial_number()}"
        self._configure_device(self.cam)
        if self.cam.is_uv_device():
            # asynchronous transfers: Aravis's default only from 0.8.28 on
            self.cam.uv_set_usb_mode(aravis.UvUsbMode.ASYNC)
            self.usb_mode = "async"
        for name in SETTING_ORDER:  # a reopened camera gets its settings back
            if name in self._settings:
                self._apply(name, self._settings[name])
        self._exposure.reset(*self._camera_exposure())
        self._auto_on = self._camera_auto_on()
        self._next_poll_s = 0.0

    def _configure_device(self, cam: Any) -> None:
        """Called once the camera is open, before any setting; a hook for benchmarks."""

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
            if self._settings.get("trigger", "off") == "off":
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
        self._collect_stream_statistics()
        self.stream = None

    def _collect_stream_statistics(self) -> None:
        """Aravis's own count of underruns (0.8.26 undercounts them; fixed in 0.8.29)."""
        if self.stream is not None:
            self._underruns_before += self._stream_underruns()
            self.stats.underruns = self._underruns_before

    def _read(self, deadline: float) -> Frame:
        if self._lost.is_set() or self.cam is None:
            raise DeviceGone(f"{self.camera_id}: camera control lost")
        ok_status = self._aravis.BufferStatus.SUCCESS
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise FrameTimeout(f"{self.camera_id}: no complete frame within the timeout")
            buf = self.stream.timeout_pop_buffer(max(0, int(remaining * 1e6)))
            if buf is None:
                if self._lost.is_set():
                    raise DeviceGone(f"{self.camera_id}: camera control lost")
                raise FrameTimeout(f"{self.camera_id}: no frame within the timeout")
            arrived = time.monotonic()
            status = buf.get_status()
            if status != ok_status:
                self.stream.push_buffer(buf)  # straight back: the camera needs it
                nick = status.value_nick
                if nick in INCOMPLETE_STATUSES:
                    self.stats.incomplete += 1
                else:
                    self.stats.failed += 1
                self.stats.last_error = f"{self.camera_id}: buffer {buf.get_frame_id()} dropped ({nick})"
                continue
            self.stats.completed += 1
            if self.stream.get_n_buffers()[0] == 0:
                self.stats.starved += 1  # every buffer is out: the camera has nowhere to write
            try:
                pixels, fmt = self._unpack(buf)
            finally:
                self.stream.push_buffer(buf)
            self.stats.unpacked_in(time.monotonic() - arrived)
            self._update_underruns()
            timestamp_s = self._host_time(buf, arrived)
            exposure_us, gain_db = self._exposure_at(timestamp_s)
            return Frame(
                pixels=pixels,
                sequence=self.next_sequence(),
                timestamp_s=timestamp_s,
                camera_id=self.camera_id,
                pixel_format=fmt,
                exposure_us=exposure_us,
                gain_db=gain_db,
                sensor_binning=self._sensor_binning(fmt),
            )

    def _exposure_at(self, timestamp_s: float) -> tuple[float | None, float | None]:
        """The exposure and gain of a frame of time ``timestamp_s``; while the camera's own
        loop drives them, re-read from the camera at most every ``AUTO_POLL_S``."""
        if self._auto_on:
            now = time.monotonic()
            if now >= self._next_poll_s:
                self._next_poll_s = now + AUTO_POLL_S
                exposure_us, gain_db = self._camera_exposure()
                self._exposure.change(from_s=now, exposure_us=exposure_us, gain_db=gain_db)
        return self._exposure.at(timestamp_s)

    def _camera_exposure(self) -> tuple[float | None, float | None]:
        """What the camera reports for exposure and gain (``None`` for what it cannot)."""
        from gi.repository import GLib

        cam = self.cam
        exposure_us: float | None = None
        gain_db: float | None = None
        try:
            if cam.is_exposure_time_available():
                exposure_us = float(cam.get_exposure_time())
        except GLib.Error:
            pass
        try:
            if cam.is_gain_available():
                gain_db = float(cam.get_gain())
        except GLib.Error:
            pass
        return exposure_us, gain_db

    def _camera_auto_on(self) -> bool:
        """Whether the camera's own ``ExposureAuto`` or ``GainAuto`` is anything but off."""
        from gi.repository import GLib

        cam, off = self.cam, self._aravis.Auto.OFF
        try:
            return bool(
                (cam.is_exposure_auto_available() and cam.get_exposure_time_auto() != off)
                or (cam.is_gain_auto_available() and cam.get_gain_auto() != off)
            )
        except GLib.Error:
            return False

    def _sensor_binning(self, fmt: str) -> int:
        dx, dy = self._settings.get("binning", (1, 1))
        if int(dx) != int(dy):
            log.warning("%s: binning %s x %s is not square; frames report %s", self.camera_id, dx, dy, dx)
        return int(dx) * (2 if fmt in BAYER else 1)

    def _unpack(self, buf: Any) -> tuple[Any, str]:
        fmt = PFNC.get(buf.get_image_pixel_format())
        if fmt is None:
            raise CorruptFrame(
                f"{self.camera_id}: unsupported pixel format 0x{buf.get_image_pixel_format():08x}"
            )
        width, height = buf.get_image_width(), buf.get_image_height()
        padding = buf.get_image_padding()
        x_pad = padding[0] if isinstance(padding, tuple) else padding.x_padding
        try:
            stride = packed_row_bytes(fmt, width) + int(x_pad)  # x padding: bytes after each line
            return unpack(
                buf.get_data(), width=width, height=height, pixel_format=fmt, stride_bytes=stride
            ), fmt
        except PixelFormatError as exc:
            raise CorruptFrame(f"{self.camera_id}: {exc}") from None

    def _update_underruns(self) -> None:
        self.stats.underruns = self._underruns_before + self._stream_underruns()

    def _stream_underruns(self) -> int:
        # ArvStream's generic counters by name (ArvGvStream overrides get_statistics())
        try:
            return int(self.stream.get_info_uint64_by_name("n_underruns"))
        except (TypeError, ValueError, AttributeError):
            return 0

    @staticmethod
    def _host_time(buf: Any, popped: float) -> float:
        """The buffer's arrival on the host, on the monotonic clock: Aravis stamps it with the
        wall clock in ns (``system_timestamp``); taken when plausible, else the pop time."""
        stamp_ns = buf.get_system_timestamp()
        if stamp_ns:
            age_s = (time.time_ns() - stamp_ns) / 1e9
            if 0.0 <= age_s < 10.0:
                return popped - age_s
        return popped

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
        if not self.cam.is_binning_available():
            out.discard("binning")
        if not self._throughput_available():
            out.discard("throughput_limit_bps")
        if not self.cam.is_feature_available("TriggerMode"):
            out.discard("trigger")
        if not (self.cam.is_exposure_auto_available() or self.cam.is_gain_auto_available()):
            out.discard("auto_exposure")
        return frozenset(out)

    def _throughput_available(self) -> bool:
        cam = self.cam
        if cam.is_uv_device() and cam.uv_is_bandwidth_control_available():
            return True
        return bool(cam.is_feature_available("DeviceLinkThroughputLimit"))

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
        if name == "binning":
            b = cam.get_binning()
            return (b.dx, b.dy) if hasattr(b, "dx") else tuple(b)
        if name == "throughput_limit_bps":
            if cam.is_uv_device() and cam.uv_is_bandwidth_control_available():
                return cam.uv_get_bandwidth()
            return cam.get_integer("DeviceLinkThroughputLimit")
        if name == "trigger":
            return self._settings.get("trigger", "off")
        if name == "auto_exposure":
            # the camera's own state: off, once or continuous (exposure's, else gain's)
            mode = cam.get_exposure_time_auto() if cam.is_exposure_auto_available() else cam.get_gain_auto()
            return str(mode.value_nick)
        return cam.get_pixel_format_as_string()

    def _set_control(self, name: str, value: Any) -> None:
        self._require_open()
        if name in ("exposure_us", "gain_db") and self._auto_driven(name):
            raise UnsupportedControl(
                f"{self.camera_id}: {name} = {value!r} refused: the camera's own automatic mode drives it "
                "(auto_exposure is continuous; set auto_exposure to off first)"
            )
        if not (self.running and name in PAYLOAD_SETTINGS):
            self._apply(name, value)
            self._settings[name] = value
            if name in ("exposure_us", "gain_db", "auto_exposure"):
                self._exposure_changed()
            return
        with self._lock:  # not while a read holds the stream (it returns within its timeout)
            self._stop()  # the payload changes: new buffers of the new size
            try:
                self._apply(name, value)
                self._settings[name] = value
            finally:
                self._start()

    def _auto_driven(self, name: str) -> bool:
        """Whether ``auto_exposure`` is continuous and the camera has an automatic mode for
        ``name`` (exposure or gain), so that the camera, not the driver, sets it."""
        if self._settings.get("auto_exposure") != "continuous":
            return False
        cam = self.cam
        return bool(
            cam.is_exposure_auto_available() if name == "exposure_us" else cam.is_gain_auto_available()
        )

    def _exposure_changed(self) -> None:
        """Note the exposure and gain now in force (as the camera reports them: it may round
        what it was asked): for every frame while nothing streams, else for the frames that
        arrive once the change has settled."""
        from gi.repository import GLib

        exposure_us, gain_db = self._camera_exposure()
        self._auto_on = self._camera_auto_on()
        if not self.running:
            self._exposure.reset(exposure_us, gain_db)
            return
        try:
            frame_rate = float(self.cam.get_frame_rate()) if self.cam.is_frame_rate_available() else None
        except GLib.Error:
            frame_rate = None
        old_exposure_us, _ = self._exposure.latest
        wait_s = settle_s(old_exposure_us=old_exposure_us, new_exposure_us=exposure_us, frame_rate=frame_rate)
        self._exposure.change(from_s=time.monotonic() + wait_s, exposure_us=exposure_us, gain_db=gain_db)

    def _control_limits(self, name: str) -> ControlLimits:
        """The camera's bounds for exposure, gain, frame rate and black level, and whether the
        driver can write the control now (not while the camera's automatic mode drives it,
        nor where the feature is read-only or locked by something the driver does not lift)."""
        self._require_open()
        if name not in FEATURES:
            return ControlLimits()
        bounds = self._bounds(name)
        lo, hi = bounds if bounds is not None else (None, None)
        return ControlLimits(lo, hi, not self._auto_driven(name) and self._feature_writable(name))

    def _bounds(self, name: str) -> tuple[float, float] | None:
        """The camera's ``(minimum, maximum)`` for a control of :data:`FEATURES`."""
        from gi.repository import GLib

        cam = self.cam
        getter: Callable[[], Any] = {
            "exposure_us": cam.get_exposure_time_bounds,
            "gain_db": cam.get_gain_bounds,
            "frame_rate": cam.get_frame_rate_bounds,
            "black_level": lambda: cam.get_float_bounds("BlackLevel"),
        }[name]
        try:
            b = getter()
        except GLib.Error:
            return None
        lo, hi = (b.min, b.max) if hasattr(b, "min") else b
        return float(lo), float(hi)

    def _feature_writable(self, name: str) -> bool:
        """Whether the GenICam feature behind ``name`` can be written: available, with write
        access, and not locked, or locked only by the automatic mode the driver switches off
        before writing. (Aravis does not check access itself: it would write a read-only
        register as readily.)"""
        from gi.repository import GLib

        aravis, cam = self._aravis, self.cam
        node = next(
            (n for n in (cam.get_device().get_feature(f) for f in FEATURES.get(name, ())) if n is not None),
            None,
        )
        if node is None:
            return True  # nothing to ask: the camera's own methods decide
        try:
            if not node.is_available():
                return False
            if node.get_actual_access_mode() not in (aravis.GcAccessMode.RW, aravis.GcAccessMode.WO):
                return False
            if node.is_locked():
                return self._has_auto(name)
        except GLib.Error:
            return False
        return True

    def _has_auto(self, name: str) -> bool:
        cam = self.cam
        if name == "exposure_us":
            return bool(cam.is_exposure_auto_available())
        if name == "gain_db":
            return bool(cam.is_gain_auto_available())
        return False

    def software_trigger(self) -> None:
        """One frame, with ``trigger`` set to ``software``."""
        self._require_open()
        self.cam.software_trigger()

    def _apply(self, name: str, value: Any) -> None:
        from gi.repository import GLib

        cam = self.cam
        try:
            if name in FEATURES:
                v = float(value)
                bounds = self._bounds(name)
                if not math.isfinite(v) or (bounds is not None and not bounds[0] <= v <= bounds[1]):
                    where = f"[{bounds[0]}, {bounds[1]}]" if bounds is not None else "a finite number"
                    raise UnsupportedControl(f"{self.camera_id}: {name} must be in {where}, got {value!r}")
                if name == "exposure_us" and cam.is_exposure_auto_available():
                    cam.set_exposure_time_auto(self._aravis.Auto.OFF)  # the driver sets it now
                elif name == "gain_db" and cam.is_gain_auto_available():
                    cam.set_gain_auto(self._aravis.Auto.OFF)
                if not self._feature_writable(name):
                    range_ = f" (range [{bounds[0]}, {bounds[1]}])" if bounds is not None else ""
                    raise UnsupportedControl(
                        f"{self.camera_id}: {name} is read-only on this camera: refused {value!r}{range_}"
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
                got = self._get_control("roi")
                if tuple(got) != (x, y, w, h):
                    raise UnsupportedControl(
                        f"{self.camera_id}: asked for region {(x, y, w, h)}, the camera set {got}"
                    )
            elif name == "binning":
                dx, dy = (int(v) for v in value)
                if dx < 1 or dy < 1:
                    raise UnsupportedControl(f"{self.camera_id}: binning must be >= 1, got {value!r}")
                cam.set_binning(dx, dy)
            elif name == "pixel_format":
                fmt = canonical(str(value))
                if fmt not in cam.dup_available_pixel_formats_as_strings():
                    raise UnsupportedControl(f"{self.camera_id}: the camera has no pixel format {fmt}")
                cam.set_pixel_format_from_string(fmt)
            elif name == "throughput_limit_bps":
                self._apply_throughput(int(value))
            elif name == "trigger":
                self._apply_trigger(str(value))
            elif name == "auto_exposure":
                self._apply_auto(value)
        except GLib.Error as exc:
            raise UnsupportedControl(f"{self.camera_id}: cannot set {name}: {exc.message}") from None
        except (TypeError, ValueError, PixelFormatError) as exc:
            raise UnsupportedControl(f"{self.camera_id}: bad value for {name}: {exc}") from None

    def _apply_throughput(self, limit_bps: int) -> None:
        cam = self.cam
        if limit_bps <= 0:
            raise UnsupportedControl(
                f"{self.camera_id}: throughput limit must be > 0 bytes/s, got {limit_bps}"
            )
        if cam.is_uv_device() and cam.uv_is_bandwidth_control_available():
            cam.uv_set_bandwidth(limit_bps)  # DeviceLinkThroughputLimit(Mode) for USB3 Vision
            return
        if not cam.is_feature_available("DeviceLinkThroughputLimit"):
            raise UnsupportedControl(f"{self.camera_id}: the camera has no DeviceLinkThroughputLimit")
        if cam.is_feature_available("DeviceLinkThroughputLimitMode"):
            cam.set_string("DeviceLinkThroughputLimitMode", "On")
        lo, hi = cam.get_integer_bounds("DeviceLinkThroughputLimit")
        if not lo <= limit_bps <= hi:
            raise UnsupportedControl(f"{self.camera_id}: throughput limit must be in [{lo}, {hi}] bytes/s")
        cam.set_integer("DeviceLinkThroughputLimit", limit_bps)

    def _apply_auto(self, mode: Any) -> None:
        """``ExposureAuto`` and ``GainAuto`` (each where the camera has it) off or continuous."""
        if mode not in AUTO_EXPOSURE_MODES:
            raise UnsupportedControl(
                f"{self.camera_id}: auto_exposure must be off or continuous, got {mode!r}"
            )
        cam = self.cam
        auto = self._aravis.Auto.OFF if mode == "off" else self._aravis.Auto.CONTINUOUS
        if not (cam.is_exposure_auto_available() or cam.is_gain_auto_available()):
            raise UnsupportedControl(f"{self.camera_id}: the camera has neither ExposureAuto nor GainAuto")
        if cam.is_exposure_auto_available():
            cam.set_exposure_time_auto(auto)
        if cam.is_gain_auto_available():
            cam.set_gain_auto(auto)

    def _apply_trigger(self, mode: str) -> None:
        cam = self.cam
        if mode not in ("off", "software", "hardware"):
            raise UnsupportedControl(
                f"{self.camera_id}: trigger must be off, software or hardware, got {mode!r}"
            )
        if mode == "off":
            cam.clear_triggers()
        elif mode == "software":
            cam.set_trigger("Software")
        else:
            cam.set_trigger("Line1")
