"""The record builder: a pure function of the scan and its frame."""

from __future__ import annotations

import copy
import dataclasses

from fzascan.pipeline.accumulate import Accumulated
from fzascan.pipeline.multicode import CodeDepth, CodeFocus
from fzascan.service.schema import Result
from fzascan.service.worker import Captured, Taken, build_record, codes_in_zone

from .conftest import OPTIONS, frame, noise, result_with, track

ZONE = (150.0, 260.0)


def depth(text: str, distance_mm: float) -> CodeDepth:
    return CodeDepth(text, distance_mm, "focus", CodeFocus(distance_mm, "region", "TOG", 1.0, 5), None)


def taken(**kw) -> Taken:
    captured = Captured(frame(7, exposure_us=900.0, gain_db=3.0, truth={"distance_mm": 200.0}), 1000.5, 20.0)
    return Taken(0, captured, kw.pop("track", None), OPTIONS, **kw)


def test_a_code_is_in_the_zone_by_its_own_distance_else_by_the_frames():
    one = result_with("A", distance_mm=200.0)
    assert codes_in_zone(one, OPTIONS, ZONE) == (True,)
    assert codes_in_zone(dataclasses.replace(one, distance_mm=340.0), OPTIONS, ZONE) == (False,)
    assert codes_in_zone(dataclasses.replace(one, distance_mm=340.0), OPTIONS, None) == (True,)
    # several codes measured per code: each by its own distance, not the frame's
    two = dataclasses.replace(
        result_with("NEAR", "FAR", distance_mm=180.0),
        code_depths={"NEAR": depth("NEAR", 180.0), "FAR": depth("FAR", 300.0)},
    )
    assert codes_in_zone(two, OPTIONS, ZONE) == (True, False)


def test_several_codes_whose_own_distances_are_pending_are_outside_the_zone():
    two = result_with("A", "B", distance_mm=200.0)  # the frame's distance lies in the zone
    assert codes_in_zone(two, OPTIONS, ZONE) == (False, False)
    # without a per-code measurement to wait for, the frame's distance places them
    flat = dataclasses.replace(OPTIONS, per_code_depth=False)
    assert codes_in_zone(two, flat, ZONE) == (True, True)
    assert codes_in_zone(two, OPTIONS, None) == (True, True)


def test_the_record_carries_the_frame_the_live_path_and_the_accumulation():
    result = result_with("A", "B", distance_mm=210.0, path="tracked")
    stack = Accumulated(noise(1), 3, 1.02, None)
    record = build_record(
        result=result,
        taken=taken(track=track("A", "B", distance_mm=205.0), stack=stack),
        in_zone=(True, False),
        new=(True, True),
        latency_ms=12.5,
    )
    assert [(c["text"], c["in_zone"], c["new"]) for c in record["codes"]] == [
        ("A", True, True),
        ("B", False, False),  # a code outside the zone is never new
    ]
    assert record["frame"] == {
        "sequence": 7,
        "camera_id": "unit",
        "pixel_format": "Mono16",
        "exposure_us": 900.0,
        "gain_db": 3.0,
        "captured_s": 1000.5,
    }
    assert record["live"] == {
        "path": "tracked",
        "focus_hint_mm": 205.0,
        "warm_start": result.quality.warm_start,
        "accumulated_frames": 3,
        "motion": 1.02,
        "accumulation_reset": None,
    }
    assert record["truth"] == {"distance_mm": 200.0} and record["latency_ms"] == 12.5
    assert "sequence" not in record and record["distance_mm"] == 210.0
    Result.model_validate({"id": 1, **record})


def test_the_same_scan_and_frame_give_the_same_record_and_are_left_as_they_were():
    result = result_with("A")
    job = taken()
    before = (copy.deepcopy(result.to_dict()), job)
    args = {"result": result, "taken": job, "in_zone": (True,), "new": (False,), "latency_ms": 3.0}
    first, second = build_record(**args), build_record(**args)
    assert first == second and first is not second
    assert result.to_dict() == before[0] and job == before[1]
    assert first["live"]["focus_hint_mm"] is None and "truth" in first
