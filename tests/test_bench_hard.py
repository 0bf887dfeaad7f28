"""bench.hard builds its scenes as the issue describes them and scores each code against its
own truth (its figures are not asserted: it is no timed test)."""

import dataclasses
import itertools
import json

import numpy as np
import pytest

from bench import hard
from pipeline.decode import Code


def test_two_code_frames_hold_two_codes_at_distances_a_quarter_apart():
    frames = list(hard.frames_two_codes(3, seed=99))
    for frame in frames:
        (_, near), (_, far) = frame.codes
        assert 160 <= near < far <= 340 and far >= 1.25 * near
        assert frame.detail["in_view_fraction"] == [1.0, 1.0]  # both wholly in view


def test_each_code_is_scored_against_its_own_distance():
    kind = hard.Kind("two-codes", "two-codes", lambda quick, seed: hard.frames_two_codes(1, seed))
    out = hard.run_kind(kind, quick=True, seed=99)
    json.dumps(out)
    assert out["frames"] == 1 and out["codes"] == 2
    (a, b) = out["rows"][0]["codes"]
    assert a["truth_mm"] != b["truth_mm"]
    for c in (a, b):
        assert c["error_pct"] == pytest.approx(100 * abs(c["found_mm"] - c["truth_mm"]) / c["truth_mm"])
    assert out["distance_error_pct"]["max"] >= out["distance_error_pct"]["mean"]
    assert out["wrong_codes"] == 0 and 0 <= out["recognition_pct"] <= 100


def test_a_codes_own_distance_is_used_where_the_scan_gives_one():
    @dataclasses.dataclass(frozen=True)
    class CodeWithDistance(Code):
        distance_mm: float | None = None

    frame = next(hard.frames_rotation(1, seed=99))
    from pipeline.scan import ScanOptions, scan

    result = scan(frame.pixels, frame.camera, ScanOptions(keep_images=False))
    text = frame.codes[0][0]
    assert hard.code_distance(result, "NOT-IN-FRAME") == (result.distance_mm, "frame")
    result.codes = [CodeWithDistance(text, "zbar", distance_mm=123.0)]
    assert hard.code_distance(result, text) == (123.0, "code")


def test_scene_kinds_name_their_effects():
    assert 0.0 in hard.ROTATIONS_DEG and max(hard.ROTATIONS_DEG) > 180
    rot = [f.detail["rotation_deg"] for f in itertools.islice(hard.frames_rotation(1, seed=99), 2)]
    assert rot == list(hard.ROTATIONS_DEG[:2])
    part = next(hard.frames_partial(0.25, 1, seed=99))
    assert part.detail["in_view_fraction"][0] == pytest.approx(0.75, abs=1e-6)
    acc = next(hard.frames_low_light_accumulated(1, seed=99))
    assert acc.detail["accumulated"] == hard.ACCUMULATED_FRAMES and acc.detail["reset"] is None
    single = next(hard.frames_low_light(1, seed=99))
    assert acc.codes == single.codes and not np.array_equal(acc.pixels, single.pixels)


def test_main_prints_the_table_and_writes_json(tmp_path, monkeypatch, capsys):
    tiny = [hard.Kind("motion-2", "motion", lambda quick, seed: hard.frames_motion(2.0, 1, seed))]
    monkeypatch.setattr(hard, "kinds", lambda: tiny)
    assert hard.main(["--quick", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["kinds"]) == {"motion-2"} and results["seed"] == 1601
    out = capsys.readouterr().out
    assert (
        "| motion-2 | 1 | 1 |" in out
        and results["kinds"]["motion-2"]["ideal_image_pct"] in (0.0, 100.0)
        and hard.TARGETS["motion"] in out
    )
    with pytest.raises(SystemExit):
        hard.main(["--kind", "fog"])
