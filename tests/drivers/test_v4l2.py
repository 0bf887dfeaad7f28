"""The V4L2 driver through its capture seam: no V4L2 device exists on the test machines."""

import glob

import cv2
import numpy as np
import pytest

from drivers.base import DeviceGone, FrameTimeout, UnsupportedControl
from drivers.v4l2 import ControlMap, V4L2Driver


class FakeCapture:
    """What cv2.VideoCapture(dev, CAP_V4L2) looks like to the driver."""

    def __init__(self, frames, width=4, height=2, opened=True):
        self.frames = list(frames)
        self.props = {cv2.CAP_PROP_FRAME_WIDTH: width, cv2.CAP_PROP_FRAME_HEIGHT: height}
        self.opened = opened
        self.calls = []

    def isOpened(self):  # noqa: N802
        return self.opened

    def read(self):
        if not self.frames:
            return False, None
        return True, self.frames.pop(0)

    def set(self, prop, value):
        self.calls.append((prop, value))
        self.props[prop] = value
        return True

    def get(self, prop):
        return self.props.get(prop, 0.0)

    def release(self):
        self.opened = False


def driver(cap, **kw):
    return V4L2Driver("/dev/video9", capture_factory=lambda dev: cap, **kw)


def test_requests_raw_grey_frames():
    cap = FakeCapture([])
    with driver(cap):
        pass
    assert (cv2.CAP_PROP_CONVERT_RGB, 0) in cap.calls
    assert (cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*"Y16 ")) in cap.calls


def test_msb_aligned_16_bit_frames_become_12_bit():
    raw = (np.arange(8, dtype=np.uint16).reshape(2, 4) * 100) << 4
    with driver(FakeCapture([raw])) as d:
        d.start()
        f = d.read(1.0)
    np.testing.assert_array_equal(f.pixels, np.arange(8).reshape(2, 4) * 100)
    assert f.pixel_format == "Mono12"


def test_flat_byte_buffers_are_unpacked_with_the_reported_size():
    raw = np.array([0x34, 0x12, 0x78, 0x56, 1, 0, 2, 0, 3, 0, 4, 0, 5, 0, 6, 0], dtype=np.uint8)
    with driver(FakeCapture([raw]), msb_aligned=False) as d:
        d.start()
        f = d.read(1.0)
    np.testing.assert_array_equal(f.pixels, [[0x1234, 0x5678, 1, 2], [3, 4, 5, 6]])


def test_control_units():
    cap = FakeCapture([])
    with driver(cap, control_map=ControlMap(exposure_unit_us=100.0, gain_units_per_db=10.0)) as d:
        d.set_control("exposure_us", 12_500)
        d.set_control("gain_db", 6.0)
        assert cap.props[cv2.CAP_PROP_EXPOSURE] == 125  # exposure_absolute counts 100 us
        assert cap.props[cv2.CAP_PROP_AUTO_EXPOSURE] == 1  # manual first
        assert cap.props[cv2.CAP_PROP_GAIN] == 60
        assert d.get_control("exposure_us") == 12_500
        with pytest.raises(UnsupportedControl, match="offset"):
            d.set_control("roi", (8, 0, 100, 100))
        with pytest.raises(UnsupportedControl, match="does not support 'black_level'"):
            d.set_control("black_level", 4)


def test_reads_never_wait_past_the_timeout():
    cap = FakeCapture([np.zeros((2, 4), np.uint16)])
    with driver(cap) as d:
        d.start()
        d.read(0.25)
    assert 1 <= cap.props[cv2.CAP_PROP_READ_TIMEOUT_MSEC] <= 250


def test_missing_device_and_end_of_stream():
    with pytest.raises(DeviceGone, match="cannot open"):
        driver(FakeCapture([], opened=False)).open()
    cap = FakeCapture([])
    with driver(cap) as d:
        d.start()
        with pytest.raises(FrameTimeout):
            d.read(0.5)
        cap.opened = False
        with pytest.raises(DeviceGone):
            d.read(0.5)


@pytest.mark.skipif(not glob.glob("/dev/video*"), reason="no V4L2 device on this machine")
def test_real_device_delivers_a_frame():  # pragma: no cover - needs hardware
    with V4L2Driver(sorted(glob.glob("/dev/video*"))[0]) as d:
        d.start()
        assert d.read(5.0).pixels.ndim == 2
