"""The Aravis driver against Aravis's own fake cameras.

In-process: the ``Fake_1`` camera, with GigE Vision discovery disabled first (it would
broadcast on every interface). Over GigE Vision: ``arv-fake-gv-camera-0.8 -i lo`` inside a
network namespace of its own (``unshare -n``), where a camera can vanish and return.
"""

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import pytest

from fzascan.drivers.base import UnsupportedControl
from tests.skips import missing, require_aravis, require_command

Aravis = require_aravis()  # GigE Vision disabled before any other Aravis call in this process

from fzascan.drivers.aravis import AravisDriver, list_devices  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def wait_until(condition: Callable[[], object], timeout_s: float = 20.0) -> None:
    """Poll ``condition`` until it holds; fail after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def test_fake_camera_streams_frames_with_controls():
    with AravisDriver("Fake_1") as d:
        assert {"exposure_us", "gain_db", "frame_rate", "roi", "pixel_format"} <= d.supported_controls()
        d.set_control("exposure_us", 5000)
        d.set_control("gain_db", 2.0)
        d.set_control("pixel_format", "Mono16")
        d.set_control("roi", (0, 0, 256, 128))
        assert d.get_control("exposure_us") == pytest.approx(5000)
        assert d.get_control("roi") == (0, 0, 256, 128)
        d.start()
        frames = [d.read(2.0) for _ in range(3)]
    assert [f.pixels.shape for f in frames] == [(128, 256)] * 3
    assert frames[0].pixel_format == "Mono16" and frames[0].exposure_us == 5000
    assert [f.sequence for f in frames] == [0, 1, 2]
    assert d.stats.delivered == 3 and d.stats.fps > 0


def test_fake_camera_refuses_bad_controls():
    with AravisDriver("Fake_1") as d:
        with pytest.raises(UnsupportedControl, match="must be in"):
            d.set_control("exposure_us", -5)
        with pytest.raises(UnsupportedControl, match="no pixel format"):
            d.set_control("pixel_format", "Mono12p")
        if "black_level" not in d.supported_controls():
            with pytest.raises(UnsupportedControl):
                d.set_control("black_level", 3)


def test_unknown_device_is_reported_not_raised_raw():
    from fzascan.drivers.base import DeviceGone

    with pytest.raises(DeviceGone, match="cannot open"):
        AravisDriver("Fake_no_such_camera").open()


def test_device_list_sees_the_fake_camera_without_gige():
    assert "Fake_1" in [d["id"] for d in list_devices(fake=True)]


def test_gige_camera_vanishes_and_returns_inside_a_namespace():
    require_command("arv-fake-gv-camera-0.8", reason="test dependency: aravis-tools is not installed")
    require_command("unshare")
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        missing("cannot create a network namespace here (unshare -n needs the privilege)")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run(
        ["unshare", "-n", sys.executable, "-m", "tests.drivers.gige_scenario"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=120,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["devices"] and out["before"] == 3
    assert out["gone"] is True and set(out["errors"]) <= {"FrameTimeout", "DeviceGone"}
    assert out["reconnected"] and out["backoff_max_s"] <= 1.0  # a returning camera is tried every second
    assert out["exposure_after"] == pytest.approx(2000.0)  # settings survive the reopen
    assert out["stats"]["reconnects"] >= 1 and out["stats"]["disconnects"] >= 1


# -- the production behaviours, on the fake camera and through the seams ---------------------
import itertools  # noqa: E402

from fzascan.drivers.aravis import MIN_BUFFERS, LinkTooSlow  # noqa: E402
from fzascan.drivers.base import DeviceGone  # noqa: E402
from fzascan.drivers.usb import link_speed_mbps  # noqa: E402


def test_open_by_serial_number():
    with AravisDriver(serial="1", fake=True) as d:
        d.start()
        assert d.read(2.0).pixels.ndim == 2
        assert d.camera_id == "Fake_1"
    with pytest.raises(DeviceGone, match="no camera with serial number 424242"):
        AravisDriver(serial="424242", fake=True).open()


@pytest.mark.parametrize("policy", ["refuse", "warn"])
def test_a_usb2_link_is_refused_or_warned_about(policy):
    probes = []

    def usb2(protocol, serial):
        probes.append((protocol, serial))
        return 480.0

    d = AravisDriver("Fake_1", link_policy=policy, link_speed_probe=usb2)
    if policy == "refuse":
        with pytest.raises(LinkTooSlow, match=r"High Speed \(USB 2\) \(480 Mbit/s\).*USB 3 port"):
            d.open()
        assert not d.is_open
    else:
        with d:
            assert d.stats.to_dict()["link_mbps"] == 480.0
            assert "480 Mbit/s" in d.link_warning
    assert probes == [("Fake", "1")]


def test_a_superspeed_link_passes_and_the_fake_has_none():
    with AravisDriver("Fake_1", link_speed_probe=lambda p, s: 5000.0) as d:
        assert d.link_warning is None and d.stats.link_mbps == 5000.0
    with AravisDriver("Fake_1") as d:  # the real probe: the fake camera is not on USB
        assert d.stats.link_mbps is None


def test_link_speed_from_sysfs(tmp_path):
    dev = tmp_path / "bus/usb/devices/2-1"
    (dev / "power").mkdir(parents=True)
    for name, value in {
        "idVendor": "199e",
        "idProduct": "9428",
        "serial": "49810524",
        "speed": "480",
    }.items():
        (dev / name).write_text(value + "\n")
    (tmp_path / "bus/usb/devices/2-1:1.0").mkdir()  # an interface, not a device
    assert link_speed_mbps("USB3Vision", "49810524", sys_root=tmp_path) == 480.0
    assert link_speed_mbps("USB3Vision", "1", sys_root=tmp_path) is None
    assert link_speed_mbps("GigEVision", "49810524", sys_root=tmp_path) is None


def test_settings_are_applied_before_streaming_and_a_new_region_restarts_the_stream():
    with AravisDriver(
        "Fake_1",
        pixel_format="Mono16",
        binning=(2, 2),
        roi=(0, 0, 320, 240),
        frame_rate=25.0,
        exposure_us=3000,
    ) as d:
        assert d.get_control("binning") == (2, 2)
        assert d.get_control("roi") == (0, 0, 320, 240)
        assert d.get_control("pixel_format") == "Mono16"
        assert d.get_control("frame_rate") == pytest.approx(25.0)
        d.start()
        first = d.read(2.0)
        d.set_control("roi", (0, 0, 160, 120))
        later = [d.read(2.0) for _ in range(3)]
    assert first.pixels.shape == (240, 320) and first.pixel_format == "Mono16"
    assert later[-1].pixels.shape == (120, 160)
    assert first.sensor_binning == 2  # each pixel spans 2 x 2 sensor pixels: the pitch doubles


def test_a_bayer_plane_reports_its_binning():
    with AravisDriver("Fake_1", pixel_format="BayerRG8", roi=(0, 0, 64, 48)) as d:
        d.start()
        f = d.read(2.0)
    assert f.pixels.shape == (24, 32) and f.sensor_binning == 2
    with AravisDriver("Fake_1", pixel_format="BayerRG8", binning=(2, 2), roi=(0, 0, 64, 48)) as d:
        d.start()
        assert d.read(2.0).sensor_binning == 4


def test_at_least_eight_buffers():
    with pytest.raises(ValueError, match="at least 8"):
        AravisDriver("Fake_1", buffers=4)
    with AravisDriver("Fake_1", frame_rate=5.0) as d:
        d.start()
        n_in, n_out = d.stream.get_n_buffers()
        assert n_in + n_out >= MIN_BUFFERS - 1  # one may be filling


def test_incomplete_buffers_are_counted_and_dropped():
    """A buffer smaller than the payload comes back SIZE_MISMATCH (what a USB 2 link does)."""
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48), frame_rate=50.0) as d:
        d.start()
        for _ in range(3):
            d.stream.push_buffer(Aravis.Buffer.new_allocate(64))
        frames = [d.read(2.0) for _ in range(12)]
        stats = d.stats.to_dict()
    assert all(f.pixels.shape == (48, 64) for f in frames)
    assert stats["incomplete"] >= 3 and stats["failed"] == 0
    assert stats["completed"] == stats["delivered"] == 12
    assert "size-mismatch" in stats["last_error"]


def test_frames_carry_host_arrival_times():
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48), frame_rate=20.0) as d:
        started = time.monotonic()
        d.start()
        # frames queue up in the stream, unread: popped together, each keeps its arrival
        wait_until(lambda: d.stream.get_n_buffers()[1] >= 3)
        popping = time.monotonic()
        frames = [d.read(2.0) for _ in range(5)]
        now = time.monotonic()
    stamps = [f.timestamp_s for f in frames]
    assert all(started <= t <= now for t in stamps)
    assert stamps[0] < popping  # it arrived before two more had queued behind it, not when popped
    assert all(a < b for a, b in itertools.pairwise(stamps)), stamps  # in order of arrival
    assert d.stats.unpack_ms is not None and d.stats.unpack_ms >= 0


def test_control_lost_reopens_with_backoff_and_keeps_settings():
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48), frame_rate=30.0, exposure_us=4000) as d:
        d.start()
        d.read(2.0)
        d.cam.get_device().emit("control-lost")
        with pytest.raises(DeviceGone, match="control lost"):
            d.read(1.0)
        assert d.gone and d.stats.disconnects == 1
        deadline = time.monotonic() + 5
        frame = None
        while frame is None and time.monotonic() < deadline:
            try:
                frame = d.read(1.0)
            except DeviceGone:
                pass
        assert frame is not None and frame.pixels.shape == (48, 64)
        assert d.stats.reconnects == 1 and not d.gone
        assert d.get_control("exposure_us") == pytest.approx(4000)


def test_throughput_cap_needs_the_feature():
    with AravisDriver("Fake_1") as d:
        assert "throughput_limit_bps" not in d.supported_controls()
        with pytest.raises(UnsupportedControl, match="does not support 'throughput_limit_bps'"):
            d.set_control("throughput_limit_bps", 200_000_000)
    with pytest.raises(UnsupportedControl, match="no DeviceLinkThroughputLimit"):
        AravisDriver("Fake_1", throughput_limit_bps=200_000_000).open()


class UsbCameraView:
    """The fake camera, seen as a USB3 Vision one (the part Aravis decides by device type)."""

    def __init__(self, cam):
        self._cam = cam
        self.usb_modes = []
        self.bandwidths = []

    def __getattr__(self, name):
        return getattr(self._cam, name)

    def is_uv_device(self):
        return True

    def uv_set_usb_mode(self, mode):
        self.usb_modes.append(mode)

    def uv_is_bandwidth_control_available(self):
        return True

    def uv_set_bandwidth(self, bps):
        self.bandwidths.append(bps)


def test_usb3_vision_cameras_get_async_transfers_and_the_throughput_cap():
    views = []

    def factory(device_id):
        views.append(UsbCameraView(Aravis.Camera.new(device_id)))
        return views[-1]

    with AravisDriver("Fake_1", camera_factory=factory, throughput_limit_bps=250_000_000) as d:
        d.start()
        d.read(2.0)
        assert d.usb_mode == "async"
    assert views[0].usb_modes == [Aravis.UvUsbMode.ASYNC]
    assert views[0].bandwidths == [250_000_000]


def test_trigger_modes_set_the_genicam_features():
    # (the in-process fake stream free-runs whatever the trigger says; the features are real)
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48)) as d:
        d.set_control("trigger", "software")
        assert d.cam.get_string("TriggerMode") == "On" and d.cam.get_string("TriggerSource") == "Software"
        assert d.get_control("trigger") == "software"
        d.start()
        d.software_trigger()
        assert d.read(2.0).pixels.shape == (48, 64)
        d.set_control("trigger", "off")
        assert d.cam.get_string("TriggerMode") == "Off"
        with pytest.raises(UnsupportedControl, match="off, software or hardware"):
            d.set_control("trigger", "sometimes")


def test_the_service_reports_the_stream_counters(tmp_path):
    import httpx

    from fzascan.service.settings import Settings
    from tests.service.conftest import live, wait_for

    driver = AravisDriver("Fake_1", roi=(0, 0, 256, 256), frame_rate=20.0)
    settings = Settings(driver="aravis", camera="paper-sim", journal_path=tmp_path / "j.sqlite3", web=False)
    with live(settings, driver) as server:
        # the worker starts the stream once its scan threads are warm (seconds on a loaded machine)
        wait_for(lambda: driver.stream is not None, timeout=60)
        driver.stream.push_buffer(Aravis.Buffer.new_allocate(64))  # one short buffer: incomplete

        def counted():
            h = httpx.get(server.url + "/health", timeout=10).json()["driver"]
            return h if h["completed"] >= 3 and h["incomplete"] >= 1 else None

        h = wait_for(counted, timeout=20)
        metrics = httpx.get(server.url + "/metrics", timeout=10).text
    assert {"completed", "incomplete", "failed", "underruns", "starved", "unpack_ms", "link_mbps"} <= set(h)
    assert 'fzascan_driver_buffers{outcome="incomplete"}' in metrics
    assert 'fzascan_driver_buffers{outcome="completed"}' in metrics


def test_a_region_change_while_another_thread_reads():
    """The worker reads in its own thread while /config changes the region: the stream is
    rebuilt under the driver's lock, so a read never meets a half-replaced stream."""
    import threading

    from fzascan.drivers.base import DriverError

    shapes, crashes = [], []
    with AravisDriver("Fake_1", roi=(0, 0, 96, 64), frame_rate=100.0) as d:
        d.start()
        stop = threading.Event()

        def reader():
            while not stop.is_set():
                try:
                    shapes.append(d.read(1.0).pixels.shape)
                except DriverError:
                    pass
                except Exception as exc:  # what the lock prevents
                    crashes.append(repr(exc))

        t = threading.Thread(target=reader)
        t.start()
        for roi in [(0, 0, 64, 48), (0, 0, 128, 32), (0, 0, 80, 40)] * 3:
            d.set_control("roi", roi)
            read = len(shapes)
            wait_until(lambda n=read: len(shapes) > n or bool(crashes))  # a read between changes
        wait_until(lambda: (shapes and shapes[-1] == (40, 80)) or bool(crashes))
        stop.set()
        t.join(5)
    assert crashes == []
    assert shapes[-1] == (40, 80)


# -- what an exposure controller needs: bounds, writability, the automatic modes, and frames
# that carry the exposure they were exposed with --------------------------------------------
from fzascan.drivers.base import ControlLimits  # noqa: E402

#: Added to the fake camera's own description: an ``ExposureAuto`` that locks the exposure
#: while it is on (as real cameras' descriptions do), and a read-only ``BlackLevel``. The
#: registers are plain memory of the fake camera, outside the ones it interprets.
AUTO_FEATURES = """
	<Enumeration Name="ExposureAuto" NameSpace="Standard">
		<EnumEntry Name="Off" NameSpace="Standard"><Value>0</Value></EnumEntry>
		<EnumEntry Name="Continuous" NameSpace="Standard"><Value>2</Value></EnumEntry>
		<pValue>ExposureAutoRegister</pValue>
	</Enumeration>
	<IntReg Name="ExposureAutoRegister" NameSpace="Custom">
		<Address>0x500</Address><Length>4</Length><AccessMode>RW</AccessMode>
		<pPort>Device</pPort><Sign>Unsigned</Sign><Endianess>BigEndian</Endianess>
	</IntReg>
	<IntSwissKnife Name="ExposureAutoOn" NameSpace="Custom">
		<pVariable Name="MODE">ExposureAutoRegister</pVariable>
		<Formula>MODE &lt;&gt; 0</Formula>
	</IntSwissKnife>
	<Float Name="BlackLevel" NameSpace="Standard">
		<pValue>BlackLevelConverter</pValue><Min>0</Min><Max>64</Max>
	</Float>
	<Converter Name="BlackLevelConverter" NameSpace="Custom">
		<FormulaTo>FROM</FormulaTo><FormulaFrom>TO</FormulaFrom><pValue>BlackLevelRegister</pValue>
	</Converter>
	<IntReg Name="BlackLevelRegister" NameSpace="Custom">
		<Address>0x504</Address><Length>4</Length><AccessMode>RO</AccessMode>
		<pPort>Device</pPort><Sign>Unsigned</Sign><Endianess>BigEndian</Endianess>
	</IntReg>
"""


def _stock_fake_xml() -> str:
    Aravis.enable_interface("Fake")
    xml = Aravis.Camera.new("Fake_1").get_device().get_genicam_xml()
    xml = xml[0] if isinstance(xml, tuple) else xml
    return (xml.decode() if isinstance(xml, bytes) else xml).lstrip()


@pytest.fixture
def fake_with_auto(tmp_path):
    """Fake cameras opened meanwhile have ``ExposureAuto`` and a read-only ``BlackLevel``;
    afterwards they get the stock description back (Aravis keeps the file name process-wide)."""
    stock = _stock_fake_xml()
    assert "<!-- Analog control -->" in stock and "<pValue>ExposureTimeAbsConverter</pValue>" in stock
    patched = stock.replace("\t<!-- Analog control -->", AUTO_FEATURES + "\n\t<!-- Analog control -->", 1)
    patched = patched.replace(
        "<pValue>ExposureTimeAbsConverter</pValue>",
        "<pIsLocked>ExposureAutoOn</pIsLocked><pValue>ExposureTimeAbsConverter</pValue>",
        1,
    )
    (tmp_path / "stock.xml").write_text(stock)
    (tmp_path / "auto.xml").write_text(patched)
    Aravis.set_fake_camera_genicam_filename(str(tmp_path / "auto.xml"))
    try:
        yield
    finally:
        Aravis.set_fake_camera_genicam_filename(str(tmp_path / "stock.xml"))


def test_limits_are_the_fake_cameras_bounds():
    with AravisDriver("Fake_1") as d:
        cam = d.cam
        for name, bounds in [
            ("exposure_us", cam.get_exposure_time_bounds()),
            ("gain_db", cam.get_gain_bounds()),
            ("frame_rate", cam.get_frame_rate_bounds()),
        ]:
            assert d.control_limits(name) == ControlLimits(bounds.min, bounds.max, True), name
        assert d.control_limits("exposure_us") == ControlLimits(10.0, 10_000_000.0, True)
        assert d.control_limits("roi") == ControlLimits()
        assert "black_level" not in d.supported_controls()  # the stock fake has none
        with pytest.raises(UnsupportedControl, match="does not support 'black_level'"):
            d.control_limits("black_level")


def test_out_of_range_values_are_refused_naming_the_range():
    with AravisDriver("Fake_1") as d:
        before = d.get_control("exposure_us")
        with pytest.raises(
            UnsupportedControl, match=r"exposure_us must be in \[10.0, 10000000.0\], got 20000000"
        ):
            d.set_control("exposure_us", 20_000_000)
        with pytest.raises(UnsupportedControl, match=r"gain_db must be in \[0.0, 10.0\], got 11"):
            d.set_control("gain_db", 11)
        with pytest.raises(UnsupportedControl, match=r"exposure_us must be in \[10.0, 10000000.0\], got nan"):
            d.set_control("exposure_us", float("nan"))
        with pytest.raises(UnsupportedControl, match="bad value for exposure_us"):
            d.set_control("exposure_us", "bright")
        assert d.get_control("exposure_us") == before  # nothing written


def test_setting_gain_switches_the_cameras_gain_auto_off():
    with AravisDriver("Fake_1") as d:
        d.cam.set_string("GainAuto", "Continuous")
        d.set_control("gain_db", 3.0)
        assert d.cam.get_string("GainAuto") == "Off"
        assert d.get_control("gain_db") == pytest.approx(3.0)


def test_setting_exposure_switches_exposure_auto_off(fake_with_auto):
    with AravisDriver("Fake_1") as d:
        d.cam.set_string("ExposureAuto", "Continuous")  # the camera's state, as found
        assert d.cam.get_device().get_feature("ExposureTimeAbs").is_locked()
        # the driver lifts that lock (it switches the automatic mode off before writing)
        assert d.control_limits("exposure_us").writable
        d.set_control("exposure_us", 2500)
        assert d.cam.get_string("ExposureAuto") == "Off"
        assert d.get_control("exposure_us") == pytest.approx(2500)
        assert d.get_control("auto_exposure") == "off"


def test_camera_mode_hands_exposure_and_gain_to_the_camera(fake_with_auto):
    with AravisDriver("Fake_1", auto_exposure="continuous", exposure_us=4000) as d:
        assert d.cam.get_string("ExposureAuto") == "Continuous"
        assert d.cam.get_string("GainAuto") == "Continuous"
        assert d.get_control("auto_exposure") == "continuous"
        assert d.get_control("exposure_us") == pytest.approx(4000)  # its starting point
        assert not d.control_limits("exposure_us").writable
        assert not d.control_limits("gain_db").writable
        with pytest.raises(UnsupportedControl, match=r"exposure_us = 3000 refused: .*automatic"):
            d.set_control("exposure_us", 3000)
        d.start()
        frame = d.read(2.0)
        assert frame.exposure_us == pytest.approx(4000) and frame.gain_db is not None
        # the service takes over again
        d.set_control("auto_exposure", "off")
        assert d.cam.get_string("ExposureAuto") == "Off" and d.cam.get_string("GainAuto") == "Off"
        assert d.control_limits("exposure_us").writable
        d.set_control("exposure_us", 3000)
        assert d.get_control("exposure_us") == pytest.approx(3000)
        with pytest.raises(UnsupportedControl, match="off or continuous"):
            d.set_control("auto_exposure", "once")


def test_service_mode_switches_the_automatic_modes_off_at_open(fake_with_auto):
    with AravisDriver("Fake_1", auto_exposure="off") as d:
        assert d.cam.get_string("ExposureAuto") == "Off" and d.cam.get_string("GainAuto") == "Off"
    with pytest.raises(ValueError, match="auto_exposure"):
        AravisDriver("Fake_1", auto_exposure="sometimes")  # type: ignore[arg-type]


def test_a_read_only_feature_is_reported_and_refused(fake_with_auto):
    with AravisDriver("Fake_1") as d:
        assert "black_level" in d.supported_controls()
        assert d.control_limits("black_level") == ControlLimits(0.0, 64.0, False)
        with pytest.raises(
            UnsupportedControl, match=r"black_level is read-only .*refused 3 \(range \[0.0, 64.0\]\)"
        ):
            d.set_control("black_level", 3)
        with pytest.raises(UnsupportedControl, match=r"black_level must be in \[0.0, 64.0\], got 100"):
            d.set_control("black_level", 100)


def test_frames_carry_the_cameras_exposure_when_none_was_set():
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48)) as d:
        exposure_us, gain_db = d.get_control("exposure_us"), d.get_control("gain_db")
        d.start()
        frame = d.read(2.0)
    assert frame.exposure_us == exposure_us and frame.exposure_us is not None
    assert frame.gain_db == gain_db and frame.gain_db is not None


def test_frames_after_a_change_carry_the_new_exposure():
    with AravisDriver("Fake_1", roi=(0, 0, 64, 48), frame_rate=100.0, exposure_us=5000, gain_db=1.0) as d:
        d.start()
        assert d.read(2.0).exposure_us == 5000
        # let frames queue up in the stream: they were exposed before the change
        deadline = time.monotonic() + 5
        while d.stream.get_n_buffers()[1] < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert d.stream.get_n_buffers()[1] >= 2
        changed_at = time.monotonic()
        d.set_control("exposure_us", 2000)
        d.set_control("gain_db", 4.0)
        frames = [d.read(2.0)]
        while frames[-1].exposure_us != 2000 and len(frames) < 100:
            frames.append(d.read(2.0))
        later = [d.read(2.0) for _ in range(10)]
    assert frames[-1].exposure_us == 2000, [f.exposure_us for f in frames]
    queued = [f for f in frames if f.timestamp_s < changed_at]
    assert len(queued) >= 2 and all(f.exposure_us == 5000 and f.gain_db == 1.0 for f in queued)
    assert {f.exposure_us for f in frames[:-1]} == {5000}
    assert all(f.exposure_us == 2000 and f.gain_db == 4.0 for f in later)
    assert [f.sequence for f in frames + later] == list(range(1, 1 + len(frames) + len(later)))
