"""The V4L2 driver through its seams: OpenCV's capture object and the ioctl call. No V4L2
device exists on the test machines; the fake kernel answers the ioctls with the structs of
linux/videodev2.h, so the packing and unpacking are the real ones."""

import errno
import glob
import time

import cv2
import numpy as np
import pytest

from fzascan.drivers import v4l2
from fzascan.drivers.base import CorruptFrame, DeviceGone, FrameTimeout, UnsupportedControl
from fzascan.drivers.v4l2 import ControlMap, V4L2Device, V4L2Driver, describe_device, fourcc_code


def test_ioctl_numbers_and_struct_sizes_match_the_kernel_header():
    # from linux/videodev2.h via a C compiler: _IOWR('V', nr, struct ...)
    assert v4l2.VIDIOC_QUERYCAP == 0x80685600 and v4l2.CAPABILITY.size == 104
    assert v4l2.VIDIOC_ENUM_FMT == 0xC0405602 and v4l2.FMTDESC.size == 64
    assert v4l2.VIDIOC_G_CTRL == 0xC008561B and v4l2.VIDIOC_S_CTRL == 0xC008561C
    assert v4l2.VIDIOC_QUERYCTRL == 0xC0445624 and v4l2.QUERYCTRL.size == 68
    assert fourcc_code("Y12 ") == 0x20323159


# (id, type, name, min, max, step, default)
TIS_37U = [
    (0x00980001, 6, "User Controls", 0, 0, 0, 0),  # a control class: not a control
    (v4l2.CID_GAIN, 1, "Gain", 0, 480, 1, 0),
    (v4l2.CID_EXPOSURE_AUTO, 3, "Auto Exposure", 0, 3, 1, 3),
    (v4l2.CID_EXPOSURE_ABSOLUTE, 1, "Exposure Time, Absolute", 1, 300000, 1, 333),
    (v4l2.TIS_EXPOSURE_US, 1, "Exposure Time (us)", 1, 30000000, 1, 33333),
    (v4l2.TIS_AUTO_SHUTTER, 2, "Auto Shutter", 0, 1, 1, 1),
    (v4l2.TIS_GAIN_CDB, 1, "Gain (dB/100)", 0, 4800, 1, 0),
    (v4l2.TIS_GAIN_AUTO, 2, "Gain Auto", 0, 1, 1, 1),
    (v4l2.TIS_TRIGGER_MODE, 2, "Trigger Mode", 0, 1, 1, 0),
    (v4l2.TIS_SOFTWARE_TRIGGER, 4, "Software Trigger", 0, 1, 1, 0),
]
UVC_ONLY = [c for c in TIS_37U if c[0] < 0x01000000]
FORMATS = [("GREY", "8-bit Greyscale"), ("Y16 ", "16-bit Greyscale"), ("RG16", "16-bit Bayer RGRG/GBGB")]


class FakeKernel:
    """A V4L2 node's ioctls: controls with ranges and flags, formats, the capability.
    ``refuse`` holds ``(id, value)`` writes answered with EINVAL (a menu without that entry)."""

    def __init__(self, controls=TIS_37U, formats=FORMATS, flags=None, refuse=()):
        self.controls = {c[0]: c for c in controls}
        self.values = {c[0]: c[6] for c in controls}
        self.flags = dict(flags or {})
        self.formats = formats
        self.refuse = set(refuse)
        self.writes = []

    def __call__(self, fd, request, buf):
        if request == v4l2.VIDIOC_QUERYCAP:
            buf[:] = v4l2.CAPABILITY.pack(
                b"uvcvideo", b"DFM 37UX178-ML", b"usb-0000:00:14.0-2", 0, 0, 0, 0, 0, 0
            )
        elif request == v4l2.VIDIOC_ENUM_FMT:
            index, kind, *_ = v4l2.FMTDESC.unpack(bytes(buf))
            if index >= len(self.formats):
                raise OSError(errno.EINVAL, "Invalid argument")
            code, desc = self.formats[index]
            buf[:] = v4l2.FMTDESC.pack(index, kind, 0, desc.encode(), fourcc_code(code), 0, 0, 0, 0)
        elif request == v4l2.VIDIOC_QUERYCTRL:
            wanted = v4l2.QUERYCTRL.unpack(bytes(buf))[0]
            if wanted & v4l2.CTRL_FLAG_NEXT_CTRL:
                after = [i for i in sorted(self.controls) if i > (wanted & ~v4l2.CTRL_FLAG_NEXT_CTRL)]
            else:  # one control by its id
                after = [wanted] if wanted in self.controls else []
            if not after:
                raise OSError(errno.EINVAL, "Invalid argument")
            cid, ctype, name, lo, hi, step, default = self.controls[after[0]]
            flags = self.flags.get(cid, 0)
            buf[:] = v4l2.QUERYCTRL.pack(cid, ctype, name.encode(), lo, hi, step, default, flags, 0, 0)
        elif request in (v4l2.VIDIOC_G_CTRL, v4l2.VIDIOC_S_CTRL):
            cid, value = v4l2.CONTROL.unpack(bytes(buf))
            if cid not in self.controls:
                raise OSError(errno.EINVAL, "Invalid argument")
            if request == v4l2.VIDIOC_S_CTRL:
                if (cid, value) in self.refuse:
                    raise OSError(errno.EINVAL, "Invalid argument")
                if self.flags.get(cid, 0) & v4l2.CTRL_FLAG_READ_ONLY:
                    raise OSError(errno.EACCES, "Permission denied")
                self.values[cid] = value
                self.writes.append((self.controls[cid][2], value))
            buf[:] = v4l2.CONTROL.pack(cid, self.values[cid])
        else:
            raise OSError(errno.ENOTTY, "Inappropriate ioctl for device")


class FakeCapture:
    """What cv2.VideoCapture(dev, CAP_V4L2) looks like to the driver."""

    def __init__(self, frames, width=4, height=2, opened=True, refuse=()):
        self.frames = list(frames)
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: width, cv2.CAP_PROP_FRAME_HEIGHT: height}
        self.opened = opened
        self.refuse = set(refuse)
        self.calls = []

    def isOpened(self):  # noqa: N802
        return self.opened

    def read(self):
        if not self.frames:
            return False, None
        return True, self.frames.pop(0)

    def set(self, prop, value):
        self.calls.append((prop, value))
        if (prop, value) in self.refuse:
            return False
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def release(self):
        self.opened = False


def driver(cap, kernel=None, **kw):
    kernel = kernel or FakeKernel()
    return V4L2Driver(
        "/dev/video9",
        capture_factory=lambda dev: cap,
        device_factory=lambda p: V4L2Device(p, ioctl=kernel),
        **kw,
    )


def test_requests_raw_frames_before_the_format():
    cap = FakeCapture([])
    with driver(cap):
        pass
    convert = cap.calls.index((cv2.CAP_PROP_CONVERT_RGB, 0))
    assert cap.calls.index((cv2.CAP_PROP_FOURCC, fourcc_code("Y16 "))) > convert


def test_a_format_the_device_refuses_names_what_it_offers():
    cap = FakeCapture([], refuse={(cv2.CAP_PROP_FOURCC, fourcc_code("Y12 "))})
    with pytest.raises(UnsupportedControl, match=r"refused Mono12 \('Y12 '\); it offers GREY, Y16 , RG16"):
        driver(cap, pixel_format="Mono12").open()


def test_msb_aligned_16_bit_frames_become_12_bit():
    raw = (np.arange(8, dtype=np.uint16).reshape(2, 4) * 100) << 4
    with driver(FakeCapture([raw])) as d:
        d.start()
        f = d.read(1.0)
    np.testing.assert_array_equal(f.pixels, np.arange(8).reshape(2, 4) * 100)
    assert f.pixel_format == "Mono12" and f.pixels.dtype == np.uint16


def test_an_8_bit_frame_for_a_16_bit_format_is_refused():
    with driver(FakeCapture([np.zeros((2, 4), np.uint8), np.zeros((2, 4, 3), np.uint8)])) as d:
        d.start()
        with pytest.raises(CorruptFrame, match="arrived as uint8"):
            d.read(1.0)
        with pytest.raises(CorruptFrame, match="3-channel"):
            d.read(1.0)


def test_raw_byte_rows_are_unpacked_with_the_reported_size():
    # what OpenCV gives for Y12 / Bayer: one row of bytesused bytes
    raw = np.array([[0x34, 0x02, 0x78, 0x05, 1, 0, 2, 0, 3, 0, 4, 0, 5, 0, 6, 0]], dtype=np.uint8)
    with driver(FakeCapture([raw]), pixel_format="Mono12", msb_aligned=False) as d:
        d.start()
        f = d.read(1.0)
    np.testing.assert_array_equal(f.pixels, [[0x234, 0x578, 1, 2], [3, 4, 5, 6]])
    bayer = (np.array([[10, 20, 30, 40], [50, 60, 70, 80]], np.uint16) << 4).view(np.uint8).reshape(1, -1)
    with driver(FakeCapture([bayer]), pixel_format="BayerRG16") as d:
        d.start()
        f = d.read(1.0)
    np.testing.assert_array_equal(f.pixels, [[10 + 20 + 50 + 60, 30 + 40 + 70 + 80]])
    assert f.sensor_binning == 2  # one plane pixel per 2 x 2 mosaic cell


def test_the_37u_controls_in_their_own_units():
    kernel = FakeKernel()
    with driver(FakeCapture([]), kernel) as d:
        assert {"exposure_us", "gain_db", "trigger"} <= d.supported_controls()
        d.set_control("exposure_us", 12_500)
        d.set_control("gain_db", 6.5)
        d.set_control("trigger", "software")
        d.software_trigger()
        assert d.get_control("exposure_us") == 12_500
        assert d.get_control("gain_db") == pytest.approx(6.5)
        with pytest.raises(UnsupportedControl, match=r"'Gain \(dB/100\)' must be in \[0, 4800\] \(dB/100\)"):
            d.set_control("gain_db", 60)
        with pytest.raises(UnsupportedControl, match="offset"):
            d.set_control("roi", (8, 0, 100, 100))
        with pytest.raises(UnsupportedControl, match="does not support 'black_level'"):
            d.set_control("black_level", 4)
    assert kernel.writes == [
        ("Auto Shutter", 0),
        ("Exposure Time (us)", 12_500),  # microseconds, as the control's name says
        ("Gain Auto", 0),
        ("Gain (dB/100)", 650),  # hundredths of a dB
        ("Trigger Mode", 1),
        ("Software Trigger", 1),
    ]


def test_standard_uvc_controls_without_the_extension_mapping():
    kernel = FakeKernel(UVC_ONLY)
    with driver(FakeCapture([]), kernel, control_map=ControlMap(gain_units_per_db=10.0)) as d:
        assert "trigger" not in d.supported_controls()
        d.set_control("exposure_us", 12_500)
        d.set_control("gain_db", 6.0)
        assert d.get_control("exposure_us") == 12_500
    assert kernel.writes == [("Auto Exposure", 1), ("Exposure Time, Absolute", 125), ("Gain", 60)]


def test_devices_lists_formats_and_controls_with_names_and_units():
    info = describe_device("/dev/video9", lambda p: V4L2Device(p, ioctl=FakeKernel()))
    assert info["card"] == "DFM 37UX178-ML" and info["driver"] == "uvcvideo"
    assert [f["fourcc"] for f in info["formats"]] == ["GREY", "Y16 ", "RG16"]
    by_name = {c["name"]: c for c in info["controls"]}
    assert "User Controls" not in by_name
    assert (
        by_name["Exposure Time (us)"]["unit"] == "us"
        and by_name["Exposure Time (us)"]["control"] == "exposure_us"
    )
    assert by_name["Exposure Time, Absolute"]["unit"] == "100 us"
    assert by_name["Gain (dB/100)"]["unit"] == "dB/100" and by_name["Gain (dB/100)"]["max"] == 4800
    assert by_name["Trigger Mode"]["control"] == "trigger" and by_name["Software Trigger"]["value"] is None
    assert describe_device("/dev/video-none")["error"].startswith("v4l2:/dev/video-none: cannot open")


def test_reads_never_wait_past_the_timeout():
    cap = FakeCapture([np.zeros((2, 4), np.uint16)])
    with driver(cap) as d:
        d.start()
        d.read(0.25)
    assert 1 <= cap.props[cv2.CAP_PROP_READ_TIMEOUT_MSEC] <= 250


def test_missing_device_and_end_of_stream():
    with pytest.raises(DeviceGone, match="cannot open"):
        driver(FakeCapture([], opened=False)).open()
    with pytest.raises(DeviceGone, match="cannot open"):
        V4L2Driver("/dev/video-none").open()
    cap = FakeCapture([])
    with driver(cap) as d:
        d.start()
        with pytest.raises(FrameTimeout):
            d.read(0.5)
        cap.opened = False
        with pytest.raises(DeviceGone):
            d.read(0.5)


# -- what an exposure controller needs ----------------------------------------------------------
from fzascan.drivers.base import ControlLimits  # noqa: E402


class StampedCapture(FakeCapture):
    """A capture whose frames carry the kernel's buffer timestamps (``CAP_PROP_POS_MSEC``, the
    monotonic clock): ``stamps`` for frames already queued, then a camera streaming at
    ``fps`` from the first read past them, a read waiting for its frame as the kernel's does."""

    def __init__(self, stamps=(), fps=200.0):
        super().__init__([])
        self.stamps = list(stamps)
        self.fps = fps
        self.next_s = None

    def read(self):
        if self.stamps:
            stamp = self.stamps.pop(0)
        else:
            now = time.monotonic()
            stamp = now if self.next_s is None else max(self.next_s, now - 1.0 / self.fps)
            self.next_s = stamp + 1.0 / self.fps
            time.sleep(max(0.0, stamp - now))  # the camera's frame clock
        self.props[cv2.CAP_PROP_POS_MSEC] = stamp * 1e3
        return True, np.zeros((2, 4), np.uint16)


def test_limits_in_the_drivers_units():
    with driver(FakeCapture([])) as d:  # the 37U's own controls
        assert d.control_limits("exposure_us") == ControlLimits(1.0, 30_000_000.0, True)
        assert d.control_limits("gain_db") == ControlLimits(0.0, 48.0, True)
        assert d.control_limits("frame_rate") == ControlLimits()  # OpenCV reports none
    uvc = ControlMap(exposure_unit_us=100.0, gain_units_per_db=10.0)
    with driver(FakeCapture([]), FakeKernel(UVC_ONLY), control_map=uvc) as d:
        assert d.control_limits("exposure_us") == ControlLimits(100.0, 30_000_000.0, True)
        assert d.control_limits("gain_db") == ControlLimits(0.0, 48.0, True)


def test_flags_say_what_cannot_be_written():
    flags = {v4l2.TIS_EXPOSURE_US: v4l2.CTRL_FLAG_READ_ONLY, v4l2.TIS_GAIN_CDB: v4l2.CTRL_FLAG_GRABBED}
    kernel = FakeKernel(flags=flags)
    with driver(FakeCapture([]), kernel) as d:
        assert d.control_limits("exposure_us") == ControlLimits(1.0, 30_000_000.0, False)
        assert not d.control_limits("gain_db").writable
        with pytest.raises(
            UnsupportedControl, match=r"exposure_us is read-only: refused 5000 \(range \[1, 30000000\]"
        ):
            d.set_control("exposure_us", 5000)
        with pytest.raises(UnsupportedControl, match=r"gain_db is grabbed .*refused 2"):
            d.set_control("gain_db", 2)
        # flags change while the device is open (a control grabbed, then released): asked afresh
        del kernel.flags[v4l2.TIS_GAIN_CDB]
        assert d.control_limits("gain_db").writable
    assert kernel.writes == []  # nothing written, not even the automatic modes
    # inactive because the automatic mode runs: the driver switches it to manual, so writable
    kernel = FakeKernel(UVC_ONLY, flags={v4l2.CID_EXPOSURE_ABSOLUTE: v4l2.CTRL_FLAG_INACTIVE})
    with driver(FakeCapture([]), kernel) as d:
        assert d.control_limits("exposure_us").writable
        d.set_control("exposure_us", 5000)
    assert kernel.writes == [("Auto Exposure", 1), ("Exposure Time, Absolute", 50)]


def test_out_of_range_values_name_the_range_in_the_drivers_units():
    with driver(FakeCapture([])) as d:
        with pytest.raises(UnsupportedControl, match=r"exposure_us must be in \[1, 30000000\], got 40000000"):
            d.set_control("exposure_us", 40_000_000)
        with pytest.raises(UnsupportedControl, match=r"gain_db must be in \[0, 48\], got 60"):
            d.set_control("gain_db", 60)
        with pytest.raises(UnsupportedControl, match="exposure_us must be a number, got 'long'"):
            d.set_control("exposure_us", "long")


def test_camera_mode_and_service_mode_on_the_37u():
    kernel = FakeKernel()
    with driver(FakeCapture([]), kernel, auto_exposure="continuous") as d:
        assert d.get_control("auto_exposure") == "continuous"
        assert not d.control_limits("exposure_us").writable and not d.control_limits("gain_db").writable
        with pytest.raises(UnsupportedControl, match=r"exposure_us = 5000 refused: .*automatic"):
            d.set_control("exposure_us", 5000)
        d.set_control("auto_exposure", "off")
        assert d.get_control("auto_exposure") == "off"
        d.set_control("exposure_us", 5000)
    assert kernel.writes == [
        ("Auto Shutter", 1),
        ("Gain Auto", 1),
        ("Auto Shutter", 0),
        ("Gain Auto", 0),
        ("Auto Shutter", 0),
        ("Exposure Time (us)", 5000),
    ]
    kernel = FakeKernel()
    with driver(FakeCapture([]), kernel, auto_exposure="off") as d:
        assert d.get_control("auto_exposure") == "off"
        with pytest.raises(UnsupportedControl, match="off or continuous"):
            d.set_control("auto_exposure", "once")
    assert kernel.writes == [("Auto Shutter", 0), ("Gain Auto", 0)]


def test_camera_mode_on_standard_uvc_controls():
    kernel = FakeKernel(UVC_ONLY)
    with driver(FakeCapture([]), kernel, auto_exposure="continuous") as d:
        assert d.get_control("auto_exposure") == "continuous"
        assert d.control_limits("gain_db").writable  # no automatic gain among these controls
    assert kernel.writes == [("Auto Exposure", v4l2.EXPOSURE_APERTURE_PRIORITY)]
    # a menu without aperture priority: full auto
    kernel = FakeKernel(UVC_ONLY, refuse={(v4l2.CID_EXPOSURE_AUTO, v4l2.EXPOSURE_APERTURE_PRIORITY)})
    with driver(FakeCapture([]), kernel, auto_exposure="continuous"):
        pass
    assert kernel.writes == [("Auto Exposure", v4l2.EXPOSURE_AUTO)]


def test_frames_carry_the_devices_values_when_none_was_set():
    with driver(StampedCapture()) as d:
        d.start()
        f = d.read(1.0)
    assert f.exposure_us == 33333.0 and f.gain_db == 0.0  # the fake 37U's defaults


def test_frames_after_a_change_carry_the_new_values():
    now = time.monotonic()
    queued = [now - 0.03, now - 0.02, now - 0.01]  # in the kernel's queue: exposed before
    cap = StampedCapture(queued, fps=200.0)
    with driver(cap, auto_exposure="off") as d:
        d.set_control("exposure_us", 4000)
        d.set_control("gain_db", 1.0)
        d.start()
        d.set_control("exposure_us", 2000)
        d.set_control("gain_db", 3.0)
        frames = [d.read(1.0)]
        while frames[-1].exposure_us != 2000 and len(frames) < 200:
            frames.append(d.read(1.0))
        later = [d.read(1.0) for _ in range(10)]
    # the buffers' own times (through the capture's milliseconds: equal to a microsecond)
    assert [f.timestamp_s for f in frames[:3]] == pytest.approx(queued, abs=1e-6)
    assert all(f.exposure_us == 4000 and f.gain_db == 1.0 for f in frames[:3])
    assert frames[-1].exposure_us == 2000 and {f.exposure_us for f in frames[:-1]} == {4000}
    assert all(f.exposure_us == 2000 and f.gain_db == 3.0 for f in later)


@pytest.mark.hardware
@pytest.mark.skipif(not glob.glob("/dev/video*"), reason="no V4L2 device on this machine")
def test_real_device_delivers_a_frame():  # pragma: no cover - needs hardware
    with V4L2Driver(sorted(glob.glob("/dev/video*"))[0]) as d:
        d.start()
        assert d.read(5.0).pixels.ndim == 2
