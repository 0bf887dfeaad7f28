import time
import types

import numpy as np
import pytest

from fzascan.drivers.base import (
    CorruptFrame,
    DeviceGone,
    Driver,
    DriverError,
    FrameTimeout,
    UnsupportedControl,
)
from fzascan.drivers.recording import RecordingWriter
from fzascan.drivers.replay import EndOfRecording, ReplayDriver
from fzascan.pipeline.optics import PRESETS


@pytest.fixture
def recording(tmp_path):
    cam = PRESETS["paper-sim"].with_shape((8, 8))
    with RecordingWriter(tmp_path / "rec", cam) as w:
        for i in range(6):
            w.add(np.full((8, 8), i), 0.05 * i, {"distance_mm": 200.0 + i, "codes": [f"c{i}"]})
    return tmp_path / "rec"


def read_all(driver, n, timeout=1.0):
    out = []
    for _ in range(n):
        try:
            out.append(driver.read(timeout))
        except DriverError as exc:
            out.append(exc)
    return out


@pytest.fixture
def replay_clock(clock, monkeypatch):
    """The fake clock for the replay driver too: its pacing and timeouts, exactly."""
    from fzascan.drivers import replay

    monkeypatch.setattr(replay, "time", types.SimpleNamespace(monotonic=clock.monotonic, sleep=clock.sleep))
    return clock


def test_plays_frames_with_truth_at_the_recorded_pace(recording, replay_clock):
    with ReplayDriver(recording) as d:
        assert isinstance(d, Driver)
        t = replay_clock.now
        d.start()
        frames = read_all(d, 6)
    assert [int(f.pixels[0, 0]) for f in frames] == [0, 1, 2, 3, 4, 5]
    assert [f.sequence for f in frames] == list(range(6))
    assert frames[3].truth["codes"] == ["c3"]
    # each frame at its recorded time after the start, neither earlier nor later
    assert [f.timestamp_s - t for f in frames] == pytest.approx([0.05 * i for i in range(6)], abs=1e-9)
    assert not frames[0].pixels.flags.writeable
    assert d.camera.shape == (8, 8)


def test_on_the_real_clock_no_frame_comes_before_its_time(recording):
    # a lower bound: a loaded machine can only make frames later
    with ReplayDriver(recording) as d:
        t = time.monotonic()
        d.start()
        frames = read_all(d, 6)
        arrived = time.monotonic()
    assert [int(f.pixels[0, 0]) for f in frames] == [0, 1, 2, 3, 4, 5]
    assert all(f.timestamp_s - t >= 0.05 * i - 1e-6 for i, f in enumerate(frames))
    assert all(f.timestamp_s <= arrived for f in frames)


def test_end_of_recording_and_loop(recording):
    with ReplayDriver(recording, fps=0) as d:
        d.start()
        read_all(d, 6)
        with pytest.raises(EndOfRecording):
            d.read(0.1)
    with ReplayDriver(recording, fps=0, loop=True) as d:
        d.start()
        frames = read_all(d, 9)
        assert [int(f.pixels[0, 0]) for f in frames] == [0, 1, 2, 3, 4, 5, 0, 1, 2]
        assert frames[-1].sequence == 8


def test_drop_and_corrupt_faults(recording):
    faults = [{"kind": "drop", "at": 1}, {"kind": "corrupt", "at": 3}]
    with ReplayDriver(recording, fps=0, faults=faults) as d:
        d.start()
        got = read_all(d, 4)
    assert [int(g.pixels[0, 0]) if not isinstance(g, Exception) else "corrupt" for g in got] == [
        0,
        2,
        "corrupt",
        4,
    ]
    assert isinstance(got[2], CorruptFrame)
    assert d.stats.dropped == 1 and d.stats.incomplete == 1 and d.stats.delivered == 3


def test_stall_times_out_then_resumes(recording, replay_clock):
    with ReplayDriver(recording, fps=100, faults=[{"kind": "stall", "at": 2, "duration_s": 0.3}]) as d:
        d.start()
        read_all(d, 2)
        t = replay_clock.now
        with pytest.raises(FrameTimeout):
            d.read(0.1)
        assert replay_clock.now - t == pytest.approx(0.1)  # the whole timeout, never past it
        frame = d.read(1.0)
        assert int(frame.pixels[0, 0]) == 2 and d.stats.timeouts == 1
        stalled_at = t + 0.01  # frame 2 was due 10 ms after frame 1 (100 fps)
        assert frame.timestamp_s == pytest.approx(stalled_at + 0.3)  # as soon as the stall ends


def test_disconnect_reconnects_with_backoff(recording, replay_clock):
    with ReplayDriver(recording, fps=0, faults=[{"kind": "disconnect", "at": 1, "duration_s": 0.25}]) as d:
        d.start()
        d.read(1.0)
        with pytest.raises(DeviceGone):
            d.read(1.0)
        t = replay_clock.now
        frame, gone_reads = None, 0
        while frame is None and gone_reads < 10:
            try:
                frame = d.read(0.5)
            except DeviceGone:
                gone_reads += 1
        assert frame is not None and int(frame.pixels[0, 0]) == 1
        assert d.stats.disconnects == 1 and d.stats.reconnects == 1
        # attempts 0.1 s after the loss (still gone: the next in 0.2 s) and 0.3 s after (back)
        assert gone_reads == 1 and frame.timestamp_s - t == pytest.approx(0.3)


def test_damaged_file_in_the_recording_is_a_corrupt_frame(recording):
    (recording / "000002.png").write_bytes(b"garbage")
    with ReplayDriver(recording, fps=0) as d:
        d.start()
        got = read_all(d, 4)
    assert isinstance(got[2], CorruptFrame) and int(got[3].pixels[0, 0]) == 3


def test_controls_and_bad_arguments(recording):
    d = ReplayDriver(recording)
    with pytest.raises(DriverError, match="not started"):
        d.read(0.1)
    d.set_control("frame_rate", 25)
    assert d.get_control("frame_rate") == 25
    with pytest.raises(UnsupportedControl, match="does not support 'exposure_us'"):
        d.set_control("exposure_us", 100)
    with pytest.raises(UnsupportedControl, match="unknown control"):
        d.set_control("zoom", 2)
    with pytest.raises(ValueError, match="fault kind"):
        ReplayDriver(recording, faults=[{"kind": "explode", "at": 0}])
    with pytest.raises(ValueError, match="duration_s"):
        ReplayDriver(recording, faults=[{"kind": "stall", "at": 0}])


def test_a_recording_cannot_be_re_exposed(recording):
    from fzascan.drivers.base import ControlLimits

    with ReplayDriver(recording, fps=0) as d:
        assert not {"exposure_us", "gain_db", "auto_exposure"} & d.supported_controls()
        for name in ("exposure_us", "gain_db"):
            with pytest.raises(UnsupportedControl, match=f"does not support '{name}'"):
                d.control_limits(name)
        assert d.control_limits("frame_rate") == ControlLimits(minimum=0.0)
        d.start()
        frame = d.read(1.0)
    assert frame.exposure_us is None and frame.gain_db is None  # the manifest stores none
