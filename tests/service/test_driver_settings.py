"""The real camera's options reach the drivers from FZASCAN_* settings (Settings.driver_spec ->
drivers.factory.make_driver, as the service builds its driver)."""

from __future__ import annotations

import pytest
from pydantic import ValidationError

from fzascan.drivers.factory import make_driver
from fzascan.service.settings import Settings, format_errors
from tests.skips import require_aravis

Aravis = require_aravis()  # GigE Vision disabled before any other Aravis call in this process


def test_aravis_options_from_the_environment_are_applied_to_the_fake_camera(monkeypatch):
    for name, value in {
        "DRIVER": "aravis",
        "DEVICE": "Fake_1",
        "PIXEL_FORMAT": "Mono16",
        "ROI": "0, 0, 320, 240",
        "FRAME_RATE": "25",
        "EXPOSURE_US": "4000",
        "LINK_POLICY": "off",
        "STREAM_BUFFERS": "10",
    }.items():
        monkeypatch.setenv(f"FZASCAN_{name}", value)
    settings = Settings()
    assert settings.roi == (0, 0, 320, 240) and settings.stream_buffers == 10
    with make_driver(settings.driver_spec()) as driver:
        driver.start()
        frame = driver.read(3.0)
        assert driver.get_control("roi") == (0, 0, 320, 240)
        assert driver.get_control("frame_rate") == pytest.approx(25.0, rel=0.05)
    assert frame.pixels.shape == (240, 320) and frame.pixel_format == "Mono16"
    assert frame.exposure_us == pytest.approx(4000)


def test_a_serial_number_reaches_the_driver(monkeypatch):
    """(Opening by serial is tested on the fake camera in tests/drivers/test_aravis.py.)"""
    monkeypatch.setenv("FZASCAN_DRIVER", "aravis")
    monkeypatch.setenv("FZASCAN_CAMERA_SERIAL", "49810524")
    monkeypatch.setenv("FZASCAN_SENSOR_BINNING", "2")
    driver = make_driver(Settings().driver_spec())  # not opened: no camera has this serial here
    assert driver.camera_id == "aravis:serial:49810524"
    assert driver.serial == "49810524" and driver.link_policy == "refuse"


@pytest.mark.parametrize(
    "env, field",
    [
        ({"ROI": "0,0,320"}, "roi"),
        ({"ROI": "-1,0,320,240"}, "roi"),
        ({"SENSOR_BINNING": "0"}, "sensor_binning"),
        ({"STREAM_BUFFERS": "4"}, "stream_buffers"),
        ({"LINK_POLICY": "ignore"}, "link_policy"),
        ({"DEVICE": "Fake_1", "CAMERA_SERIAL": "GV01"}, "CAMERA_SERIAL"),
    ],
)
def test_bad_camera_options_are_refused_by_name(monkeypatch, env, field):
    monkeypatch.setenv("FZASCAN_DRIVER", "aravis")
    for name, value in env.items():
        monkeypatch.setenv(f"FZASCAN_{name}", value)
    with pytest.raises((ValidationError, ValueError)) as info:
        Settings()
    assert field in format_errors(info.value)


def test_the_mains_setting_reaches_the_flicker_estimate():
    def mains(value):
        return Settings(driver="aravis", mains_hz=value).scan_options().flicker.mains_hz

    assert mains("auto") is None and mains(60) == 60.0 and mains("50") == 50.0
