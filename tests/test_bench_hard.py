"""bench.hard builds its scenes as the issue describes them and scores each code against its
own truth (its figures are not asserted: it is no timed test)."""

import dataclasses
import io
import itertools
import json
import types

import pytest

from fzascan.bench import hard
from fzascan.bench.engine import Engine
from fzascan.bench.registry import Context, protocols
from fzascan.pipeline.decode import Code
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render
from fzascan.pipeline.sim.render import in_view_fraction


def test_two_code_frames_hold_two_codes_at_distances_a_quarter_apart():
    for spec in hard.frames_two_codes(3, seed=99):
        (_, near), (_, far) = spec.codes
        assert 160 <= near < far <= 340 and far >= 1.25 * near
        assert [in_view_fraction(o, spec.camera) for o in spec.scene.objects] == [1.0, 1.0]


def test_each_code_is_scored_against_its_own_distance():
    kind = hard.Kind("two-codes", "two-codes", lambda quick, seed: hard.frames_two_codes(1, seed))
    out = hard.run_kind(kind, quick=True, seed=99)
    json.dumps(out)
    assert out["frames"] == 1 and out["codes"] == 2
    row = out["rows"][0]
    assert row["in_view_fraction"] == [1.0, 1.0] and len(row["ideal_decoded"]) == 2
    (a, b) = row["codes"]
    assert a["truth_mm"] != b["truth_mm"]
    for c in (a, b):
        assert c["error_pct"] == pytest.approx(100 * abs(c["found_mm"] - c["truth_mm"]) / c["truth_mm"])
    assert out["distance_error_pct"]["max"] >= out["distance_error_pct"]["mean"]
    assert out["wrong_codes"] == 0 and 0 <= out["recognition_pct"] <= 100


def test_a_codes_own_distance_is_used_where_the_scan_gives_one():
    @dataclasses.dataclass(frozen=True)
    class CodeWithDistance(Code):
        distance_mm: float | None = None

    spec = next(hard.frames_rotation(1, seed=99))
    result = scan(render(spec.scene)[0], spec.camera, ScanOptions(keep_images=False))
    text = spec.codes[0][0]
    assert hard.code_distance(result, "NOT-IN-FRAME") == (result.distance_mm, "frame")
    result.codes = [CodeWithDistance(text, "zbar", distance_mm=123.0)]
    assert hard.code_distance(result, text) == (123.0, "code")
    # the per-code path's record: code_depths by text
    depth = types.SimpleNamespace(distance_mm=321.0)
    result.code_depths = {text: depth}
    assert hard.code_distance(result, text) == (321.0, "code")


def test_scene_kinds_name_their_effects():
    assert 0.0 in hard.ROTATIONS_DEG and max(hard.ROTATIONS_DEG) > 180
    rot = [s.scene.objects[0].rotation_deg for s in itertools.islice(hard.frames_rotation(1, seed=99), 3)]
    assert rot == list(hard.ROTATIONS_DEG[:3])
    tilt = next(hard.frames_tilt(30.0, 1, seed=99)).scene.objects[0]
    assert tilt.tilt_deg == 30.0 and 200 <= tilt.distance_mm <= 350
    part = next(hard.frames_partial(0.25, 1, seed=99))
    assert in_view_fraction(part.scene.objects[0], part.camera) == pytest.approx(0.75, abs=1e-6)
    blur = next(hard.frames_motion(2.0, 1, seed=99)).scene.effects[0]
    assert blur["name"] == "motion_blur" and blur["length_modules"] == 2.0
    acc = next(hard.frames_low_light_accumulated(1, seed=99))
    single = next(hard.frames_low_light(1, seed=99))
    assert acc.scene == single.scene and acc.accumulate == hard.ACCUMULATED_FRAMES and single.accumulate == 1
    row = hard.hard_frame(acc)
    assert row["accumulated"] == hard.ACCUMULATED_FRAMES and row["reset"] is None  # a still scene


def test_the_protocol_is_registered_and_runs_on_the_engine(tmp_path, monkeypatch):
    p = protocols()["hard"]
    assert p.engine and p.quick.frames < p.full.frames
    tiny = [hard.Kind("motion-2", "motion", lambda quick, seed: hard.frames_motion(2.0, 2, seed))]
    monkeypatch.setattr(hard, "kinds", lambda: tiny)
    ctx = Context("hard", 7, True, tmp_path, Engine(serial=True), io.StringIO())
    section = p.run(ctx, p.quick)
    assert section["kinds"]["motion-2"]["frames"] == 2
    lines = p.report(section)
    assert lines[0].startswith("## Hard scenes") and any(
        line.startswith("| motion-2 | 2 | 2 |") for line in lines
    )


def test_main_prints_the_table_and_writes_json(tmp_path, monkeypatch, capsys):
    tiny = [hard.Kind("motion-2", "motion", lambda quick, seed: hard.frames_motion(2.0, 1, seed))]
    monkeypatch.setattr(hard, "kinds", lambda: tiny)
    assert hard.main(["--quick", "--out", str(tmp_path)]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results["kinds"]) == {"motion-2"} and results["seed"] == 1601
    assert results["kinds"]["motion-2"]["ideal_image_pct"] == 100.0  # a 2-module blur still reads
    out = capsys.readouterr().out
    assert "| motion-2 | 1 | 1 |" in out and hard.TARGETS["motion"] in out
    with pytest.raises(SystemExit):
        hard.main(["--kind", "fog"])


def test_the_ideal_image_column_tells_a_readable_code_from_one_mostly_out_of_view():
    """Its two outcomes on the render's truth alone: the ideal image of a whole code decodes,
    that of a code with 60 % of it off the sensor cannot."""
    for spec, readable in [
        (next(hard.frames_motion(2.0, 1, seed=1601)), True),
        (next(hard.frames_partial(0.6, 1, seed=1601)), False),
    ]:
        _, truth = render(spec.scene)
        assert hard._truth_detail(truth, list(spec.codes))["ideal_decoded"] == [readable], spec.kind
