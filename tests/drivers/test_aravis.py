"""The Aravis driver against Aravis's own fake cameras.

In-process: the ``Fake_1`` camera, with GigE Vision discovery disabled first (it would
broadcast on every interface). Over GigE Vision: ``arv-fake-gv-camera-0.8 -i lo`` inside a
network namespace of its own (``unshare -n``), where a camera can vanish and return.
"""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.base import UnsupportedControl

gi = pytest.importorskip("gi")
try:
    gi.require_version("Aravis", "0.8")
    from gi.repository import Aravis
except (ValueError, ImportError):
    pytest.skip("Aravis 0.8 typelib not installed", allow_module_level=True)

Aravis.disable_interface("GigEVision")  # before any other Aravis call in this process

from drivers.aravis import AravisDriver, list_devices  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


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
    from drivers.base import DeviceGone

    with pytest.raises(DeviceGone, match="cannot open"):
        AravisDriver("Fake_no_such_camera").open()


def test_device_list_sees_the_fake_camera_without_gige():
    assert "Fake_1" in [d["id"] for d in list_devices(fake=True)]


@pytest.mark.skipif(shutil.which("arv-fake-gv-camera-0.8") is None, reason="aravis-tools not installed")
@pytest.mark.skipif(shutil.which("unshare") is None, reason="unshare not available")
def test_gige_camera_vanishes_and_returns_inside_a_namespace():
    probe = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if probe.returncode != 0:
        pytest.skip("cannot create a network namespace here")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    run = subprocess.run(
        ["unshare", "-n", sys.executable, "-m", "tests.drivers.gige_scenario"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=60,
    )
    assert run.returncode == 0, run.stderr[-2000:]
    out = json.loads(run.stdout.strip().splitlines()[-1])
    assert out["devices"] and out["before"] == 3
    assert out["gone"] is True and set(out["errors"]) <= {"FrameTimeout", "DeviceGone"}
    assert out["reconnect_s"] is not None and out["reconnect_s"] < 2.0
    assert out["exposure_after"] == pytest.approx(2000.0)  # settings survive the reopen
    assert out["stats"]["reconnects"] >= 1 and out["stats"]["disconnects"] >= 1
