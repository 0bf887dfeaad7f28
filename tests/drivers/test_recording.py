import json

import numpy as np
import pytest

from fzascan.drivers.recording import RecordingError, RecordingWriter, read_recording
from fzascan.pipeline.optics import PRESETS


def test_round_trip(tmp_path):
    cam = PRESETS["paper-sim"].with_shape((16, 24))
    frames = [np.random.default_rng(i).integers(0, 4096, (16, 24)) for i in range(3)]
    with RecordingWriter(tmp_path / "rec", cam) as w:
        for i, f in enumerate(frames):
            w.add(f, 0.1 * i, {"distance_mm": 200.0 + i, "codes": [f"c{i}"]})
    rec = read_recording(tmp_path / "rec")
    assert rec.camera == cam and len(rec) == 3
    assert [f.timestamp_s for f in rec.frames] == [0.0, 0.1, 0.2]
    assert rec.frames[2].truth == {"distance_mm": 202.0, "codes": ["c2"]}
    for i, f in enumerate(frames):
        np.testing.assert_array_equal(rec.read(i), f)


def test_manifest_is_valid_after_every_frame(tmp_path):
    w = RecordingWriter(tmp_path / "rec", PRESETS["paper-sim"].with_shape((4, 4)))
    w.add(np.zeros((4, 4)), 0.0)
    assert len(read_recording(tmp_path / "rec")) == 1  # readable before close
    w.add(np.ones((4, 4)), 1.0)
    assert len(read_recording(tmp_path / "rec")) == 2


def test_writer_refuses_non_integer_frames_and_non_empty_dirs(tmp_path):
    w = RecordingWriter(tmp_path / "rec", PRESETS["paper-sim"])
    with pytest.raises(RecordingError, match="integer ADU"):
        w.add(np.full((4, 4), 0.5), 0.0)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(RecordingError, match="not empty"):
        RecordingWriter(tmp_path / "busy", PRESETS["paper-sim"])


@pytest.mark.parametrize(
    "manifest, message",
    [
        ("{", "unreadable manifest"),
        (json.dumps({"camera": {}}), "'frames' list"),
        (json.dumps({"camera": {"pitch_mm": 1}, "frames": []}), "invalid camera"),
        (
            json.dumps({"camera": PRESETS["paper-sim"].to_dict(), "frames": [{"file": "../x.png"}]}),
            "plain name",
        ),
        (
            json.dumps(
                {
                    "camera": PRESETS["paper-sim"].to_dict(),
                    "frames": [{"file": "a.png", "timestamp_s": 2}, {"file": "b.png", "timestamp_s": 1}],
                }
            ),
            "non-decreasing",
        ),
    ],
)
def test_bad_manifests(tmp_path, manifest, message):
    (tmp_path / "manifest.json").write_text(manifest)
    with pytest.raises(RecordingError, match=message):
        read_recording(tmp_path)


def test_not_a_recording(tmp_path):
    with pytest.raises(RecordingError, match="not a recording"):
        read_recording(tmp_path)
