"""``drivers.factory``: one way to build a driver and to name a camera, for the service and the
CLI; and the recording writers ``fzascan record`` is a shell over (``drivers.recording``)."""

import json

import numpy as np
import pytest

from fzascan.drivers.factory import CameraError, DriverSpec, load_camera, make_driver, resolve_camera
from fzascan.drivers.frame_files import write_frame
from fzascan.drivers.recording import (
    RecordingError,
    RecordingWriter,
    read_recording,
    record_driver,
    write_recording,
)
from fzascan.drivers.replay import ReplayDriver
from fzascan.drivers.sim import SceneError, SimDriver, load_scene, scene_frames
from fzascan.pipeline.optics import PRESETS


@pytest.fixture
def recording(tmp_path):
    cam = PRESETS["paper-sim"].with_shape((8, 8))
    with RecordingWriter(tmp_path / "rec", cam) as w:
        for i in range(6):
            w.add(np.full((8, 8), i), 0.05 * i, {"distance_mm": 200.0 + i, "codes": [f"c{i}"]})
    return tmp_path / "rec"


QR_SCENE = {
    "camera": "paper-sim",
    "objects": [{"kind": "qr", "payload": "F", "version": 1, "ecc": "L", "side_mm": 200, "distance_mm": 250}],
    "effects": [{"name": "quantize", "bits": 12}],
}


def test_load_camera_takes_a_preset_or_a_json_file_and_says_why_not(tmp_path):
    assert load_camera("dfm37ux178") is PRESETS["dfm37ux178"]
    path = tmp_path / "cam.json"
    path.write_text(json.dumps({"pitch_mm": 0.01, "zone_radius_mm": 0.3, "mask_distance_mm": 2.5}))
    assert load_camera(str(path)).mask_distance_mm == 2.5
    with pytest.raises(CameraError, match="neither a preset"):
        load_camera("no-such-preset")
    path.write_text("{")
    with pytest.raises(CameraError, match="invalid camera description"):
        load_camera(str(path))
    with pytest.raises(CameraError, match="neither a preset"):
        load_camera(str(tmp_path))  # a directory is not a camera file


def test_resolve_camera_prefers_the_setting_then_the_source_then_the_default(recording):
    driver = make_driver(DriverSpec("replay", source=recording))
    assert resolve_camera(driver, "dfm37ux178") is PRESETS["dfm37ux178"]
    assert resolve_camera(driver).shape == (8, 8)  # the manifest's
    driver.camera = None  # a source that knows no camera (a live one)
    assert resolve_camera(driver) is PRESETS["dfm37ux178"]
    assert resolve_camera(driver, default="paper-sim") is PRESETS["paper-sim"]


def test_make_driver_builds_each_kind_from_its_spec(recording, tmp_path):
    replay = make_driver(DriverSpec("replay", source=recording, fps=0, loop=True))
    assert isinstance(replay, ReplayDriver)
    with replay:
        replay.start()
        assert [int(replay.read(1.0).pixels[0, 0]) for _ in range(7)] == [0, 1, 2, 3, 4, 5, 0]  # looped
    scene = tmp_path / "scene.json"
    scene.write_text(json.dumps(QR_SCENE))
    sim = make_driver(DriverSpec("sim", source=scene))
    assert isinstance(sim, SimDriver) and sim.fps == 2.0 and sim.camera is PRESETS["paper-sim"]
    assert make_driver(DriverSpec("sim", source=scene, fps=5.0)).fps == 5.0
    with pytest.raises(ValueError, match="needs a recording directory"):
        DriverSpec("replay")
    with pytest.raises(ValueError, match="driver must be one of"):
        DriverSpec("gige")  # type: ignore[arg-type]


def test_a_scene_file_loads_its_images_relative_to_itself(tmp_path):
    (tmp_path / "scenes").mkdir()
    write_frame(tmp_path / "scenes/logo.png", (np.arange(64 * 64).reshape(64, 64) % 255).astype(np.uint8))
    path = tmp_path / "scenes/image.json"
    obj = {"kind": "image", "path": "logo.png", "side_mm": 150, "distance_mm": 200}
    path.write_text(json.dumps({"camera": "paper-sim", "objects": [obj]}))
    assert load_scene(path).objects[0].kind == "image"
    path.write_text(json.dumps({"camera": "paper-sim", "objects": [{**obj, "path": "missing.png"}]}))
    with pytest.raises(SceneError, match="image.json"):
        load_scene(path)


def test_scene_frames_sweep_and_number_and_refuse_mixed_cameras(tmp_path):
    path = tmp_path / "s.json"
    path.write_text(json.dumps(QR_SCENE))
    scene = load_scene(path)
    frames = list(
        scene_frames([scene], frames=3, fps=10.0, sweep_distance_mm=(180.0, 300.0), vary_payload=True)
    )
    assert [t for _, t, _ in frames] == [0.0, 0.1, 0.2]
    assert [m["distance_mm"] for _, _, m in frames] == [180.0, 240.0, 300.0]
    assert [m["codes"] for _, _, m in frames] == [["F #0"], ["F #1"], ["F #2"]]
    other = load_scene(path)
    other = type(other)(camera=PRESETS["dfm37ux178"], objects=other.objects, effects=other.effects)
    with pytest.raises(SceneError, match="same camera"):
        scene_frames([scene, other], frames=2, fps=10.0)
    with pytest.raises(SceneError, match="--fps"):
        scene_frames([scene], frames=2, fps=0.0)


def test_write_recording_reports_each_frame(tmp_path):
    seen = []
    frames = [(np.full((8, 8), i), 0.1 * i, {"distance_mm": 100.0}) for i in range(3)]
    assert write_recording(tmp_path / "r", PRESETS["paper-sim"], frames, on_frame=seen.append) == 3
    assert seen == [1, 2, 3] and len(read_recording(tmp_path / "r")) == 3


def test_record_driver_skips_damaged_frames_and_reports_progress(recording, tmp_path):
    driver = ReplayDriver(recording, fps=0, faults=[{"kind": "corrupt", "at": 2}])
    progress, skipped = [], []
    done = record_driver(
        driver,
        tmp_path / "out",
        frames=4,
        timeout_s=1.0,
        default_camera=lambda: PRESETS["dfm37ux178"],
        on_frame=lambda written, skips: progress.append((written, skips)),
        on_skip=skipped.append,
    )
    assert (done.written, done.skipped) == (4, 1) and len(skipped) == 1
    assert progress == [(1, 0), (2, 0), (3, 1), (4, 1)]
    rec = read_recording(tmp_path / "out")
    assert [int(rec.read(i)[0, 0]) for i in range(4)] == [0, 1, 3, 4]
    assert rec.camera.shape == (8, 8) and rec.frames[0].timestamp_s == 0.0  # the source's camera
    assert rec.frames[1].truth["codes"] == ["c1"]


def test_record_driver_failures_say_how_many_frames_were_written(recording, tmp_path):
    driver = ReplayDriver(recording, fps=0)  # six frames, no loop: the seventh read ends it
    with pytest.raises(RecordingError, match="^after 6 frames: "):
        record_driver(
            driver, tmp_path / "out", frames=10, timeout_s=1.0, default_camera=lambda: PRESETS["paper-sim"]
        )
    assert len(read_recording(tmp_path / "out")) == 6  # every frame written stays readable
