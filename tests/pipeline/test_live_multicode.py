"""Several codes at several depths in a live stream (pipeline.live with pipeline.multicode).

A recorded sequence of two codes side by side at 180 and 300 mm goes through the live paths
as the service's worker runs them (each frame's track from the previous ones, each
refinement job's outcome applied before the next frame): the codes are published at once
at the frame's focus, and their later results carry each code's own distance, within a
tolerance that no one distance for the frame meets.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np
import pytest

from fzascan.pipeline.accumulate import FrameAccumulator
from fzascan.pipeline.live import LiveOptions, LiveScan, Refined, Track, next_track, refined_track, scan_live
from fzascan.pipeline.multicode import CodeDepth, CodeDepths, CodeFocus
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import Refinement
from fzascan.pipeline.scan import ScanOptions
from fzascan.pipeline.sim import Scene, SceneObject, render
from tests.conftest import NOISY

CAM = PRESETS["paper-sim"]
OPTIONS = ScanOptions(keep_images=False, confirm=False)
NEAR_MM, FAR_MM = 180.0, 300.0
TRUTH = {"NEAR-CODE": NEAR_MM, "FAR-CODE": FAR_MM}
#: within this of each code's own distance: no one distance is within it of both (180 vs 300 mm)
TOLERANCE = 0.03


@functools.lru_cache(maxsize=32)
def scene_frame(seed: int, codes: tuple[str, ...] = ("NEAR-CODE", "FAR-CODE")) -> np.ndarray:
    """Two 120 mm codes side by side (the near one on the left), or the ones named; each
    seed is a fresh noise draw of the same scene."""
    placed = {
        "NEAR-CODE": SceneObject("qr", NEAR_MM, 120.0, (-70.0, 0.0), payload="NEAR-CODE", version=2),
        "FAR-CODE": SceneObject("qr", FAR_MM, 120.0, (70.0, 5.0), payload="FAR-CODE", version=2, ecc="Q"),
    }
    frame, _ = render(Scene(CAM, tuple(placed[c] for c in codes), NOISY, seed))
    frame.setflags(write=False)
    return frame


def run_stream(frames: list[np.ndarray], track: Track | None = None) -> list[LiveScan]:
    """Frames in order through the live paths, the track carried as the worker carries it
    (the motion test alone, as with accumulation off), each job applied before the next frame."""
    motion = FrameAccumulator(2, 1.5)
    out = []
    for seq, frame in enumerate(frames):
        probe = motion.add(frame)
        moved = probe.motion is None or probe.reset is not None
        live = scan_live(frame, CAM, OPTIONS, live=LiveOptions(), track=track, moved=moved, sequence=seq)
        track = next_track(track, live)
        if live.refine is not None and live.track is not None:
            track = refined_track(track, measured=live.track, refined=live.refine(), sequence=seq)
        out.append(live)
    return out


@pytest.fixture(scope="module")
def two_code_stream() -> list[LiveScan]:
    return run_stream([scene_frame(600 + s) for s in range(4)])


def test_the_premise_no_one_distance_is_within_tolerance_of_both_codes():
    middle = 2 * NEAR_MM * FAR_MM / (NEAR_MM + FAR_MM)  # the best a single distance can do
    assert abs(middle - NEAR_MM) / NEAR_MM > TOLERANCE and abs(middle - FAR_MM) / FAR_MM > TOLERANCE


def test_both_codes_are_published_at_once_then_each_with_its_own_distance(two_code_stream):
    first, *later = two_code_stream
    # the first frame: both texts at once, at the frame's focus, no per-code work on its path
    assert {c.text for c in first.result.codes} == set(TRUTH)
    assert first.result.path in ("bp", "early", "full") and first.result.distance_source == "focus"
    assert first.result.code_depths is None
    assert all(c["distance_mm"] is None for c in first.result.to_dict()["codes"])
    for live in later:
        r = live.result
        record = {c["text"]: c for c in r.to_dict()["codes"]}
        assert set(record) == set(TRUTH), r.path
        for text, z in TRUTH.items():
            own = record[text]["distance_mm"]
            assert own is not None and abs(own - z) / z < TOLERANCE, (text, own)
            assert record[text]["distance_source"] in ("refined", "focus")
        # the frame's distance is the nearest code's, and it is not the far code's
        assert r.distance_mm == pytest.approx(record["NEAR-CODE"]["distance_mm"])
        assert abs(r.distance_mm - FAR_MM) / FAR_MM > TOLERANCE
        assert r.distance_source == "tracked"


def test_tracked_frames_of_two_codes_keep_both_distances(two_code_stream):
    tracked = [live.result for live in two_code_stream if live.result.path == "tracked"]
    assert len(tracked) >= 2
    for r in tracked:
        assert r.quality.admm_iterations <= LiveOptions().tracked_iterations
        assert r.code_depths is not None
        distances = sorted(d.distance_mm for d in r.code_depths.values())
        assert len(distances) == 2 and distances[1] / distances[0] > 1.5  # 300 / 180, not collapsed
        # re-read at the frame's focus, where the measurement read both, not at either code's
        assert NEAR_MM * 1.05 < r.focus.distance_mm < FAR_MM * 0.95


def test_a_code_that_leaves_is_measured_afresh_not_given_its_old_distance(two_code_stream):
    *_, last = two_code_stream
    track = next_track(None, last)
    assert track is not None and len(track.code_depths) == 2
    near_only = scene_frame(700, ("NEAR-CODE",))
    live = scan_live(near_only, CAM, OPTIONS, live=LiveOptions(), track=track, moved=False, sequence=10)
    assert [c.text for c in live.result.codes] == ["NEAR-CODE"]
    assert live.result.path in ("bp", "early", "full")  # the tracked pair is not what the frame shows
    assert abs(live.result.distance_mm - NEAR_MM) / NEAR_MM < 0.05


def test_a_still_scene_measured_afresh_keeps_every_codes_own_distance(two_code_stream):
    """When the tracked path does not answer (here: a tracked text the frame lacks), the
    frame is measured afresh; the scene did not move, so its codes keep their distances
    rather than taking the frame's focus, and no code the tracked attempt read is lost."""
    *_, last = two_code_stream
    track = next_track(None, last)
    assert track is not None
    ghost = dataclasses.replace(track, texts=track.texts | {"GHOST"})
    live = scan_live(
        scene_frame(730), CAM, OPTIONS, live=LiveOptions(), track=ghost, moved=False, sequence=11
    )
    r = live.result
    assert r.path in ("bp", "early", "full") and {c.text for c in r.codes} == set(TRUTH)
    assert r.code_depths is not None and r.distance_source == "tracked"
    for text, z in TRUTH.items():
        assert abs(r.code_depths[text].distance_mm - z) / z < TOLERANCE
    assert live.track is not None and live.track.texts == set(TRUTH) and len(live.track.code_depths) == 2
    assert live.refine is not None  # its own job measures the frame again


def test_a_code_that_joins_a_tracked_one_is_measured_afresh():
    alone = run_stream([scene_frame(710 + s, ("NEAR-CODE",)) for s in range(2)])
    assert alone[-1].result.path == "tracked"
    track = next_track(None, alone[-1])
    assert track is not None and track.texts == {"NEAR-CODE"}
    joined = scan_live(
        scene_frame(720), CAM, OPTIONS, live=LiveOptions(), track=track, moved=False, sequence=5
    )
    # never reported as tracked at the near code's distance: measured as a new scene
    assert joined.result.path != "tracked"
    assert joined.refine is not None and joined.track is not None
    refined = joined.refine()
    assert refined.depths is not None and set(refined.depths.depths) == set(TRUTH)
    for text, z in TRUTH.items():
        assert abs(refined.depths.depths[text].distance_mm - z) / z < TOLERANCE


def _depth(text: str, z: float) -> CodeDepth:
    fit = Refinement(distance_mm=z, start_mm=z, evaluations=5, correlation=0.9)
    return CodeDepth(text, z, "refined", CodeFocus(z, "region", "wtn", 1.0, 7), fit)


def test_a_per_code_job_gives_the_track_every_codes_distance_and_the_nearest_for_the_frame():
    measured = Track(
        texts=frozenset({"A", "B"}),
        distance_mm=240.0,
        distance_source="focus",
        distance_sequence=4,
        focus_distance_mm=240.0,
    )
    depths = CodeDepths([], {"A": _depth("A", 181.0), "B": _depth("B", 299.0)})
    recon = np.zeros((4, 4), np.float32)
    track = refined_track(
        measured,
        measured=measured,
        refined=Refined(refinement=depths.nearest.refinement, recon=recon, confirmed=(), depths=depths),
        sequence=4,
    )
    assert track is not None and track.distance_mm == 181.0 and track.distance_source == "refined"
    assert {t: d.distance_mm for t, d in track.code_depths.items()} == {"A": 181.0, "B": 299.0}
    assert track.scan_mm == 240.0  # several codes: re-read where the frame read them all
    # a newer measurement after the codes moved in depth wins over the older frame's job
    newer = Track(
        texts=frozenset({"A", "B"}),
        distance_mm=250.0,
        distance_source="focus",
        distance_sequence=9,
        focus_distance_mm=250.0,
    )
    assert (
        refined_track(
            newer,
            measured=measured,
            refined=Refined(refinement=None, recon=recon, confirmed=(), depths=depths),
            sequence=4,
        )
        is newer
    )
    # one of the same still scene takes the job's distances, and its own job still lands later
    again = Track(
        texts=frozenset({"A", "B"}),
        distance_mm=241.0,
        distance_source="focus",
        distance_sequence=9,
        focus_distance_mm=241.0,
    )
    taken = refined_track(
        again,
        measured=measured,
        refined=Refined(refinement=None, recon=recon, confirmed=(), depths=depths),
        sequence=4,
    )
    assert taken is not None and taken.distance_mm == 181.0 and len(taken.code_depths) == 2
    assert taken.distance_sequence == 9
    later = CodeDepths([], {"A": _depth("A", 180.0), "B": _depth("B", 300.0)})
    landed = refined_track(
        taken,
        measured=again,
        refined=Refined(refinement=None, recon=recon, confirmed=(), depths=later),
        sequence=9,
    )
    assert landed is not None and landed.code_depths["B"].distance_mm == 300.0
    # one code keeps scanning at its own distance
    one = Track(
        texts=frozenset({"A"}),
        distance_mm=201.0,
        distance_source="refined",
        distance_sequence=2,
        focus_distance_mm=196.0,
    )
    assert one.scan_mm == 201.0


def test_what_a_tracked_frame_must_read():
    track = Track(
        texts=frozenset({"A", "B"}),
        distance_mm=181.0,
        distance_source="refined",
        distance_sequence=4,
        focus_distance_mm=240.0,
        code_depths={"C": _depth("C", 320.0)},
    )
    assert track.reads({"A", "B"}) and track.reads({"A", "B", "C"})  # C: found by the job
    assert not track.reads({"A"})  # B left or was not read: measured afresh
    assert not track.reads({"A", "B", "D"})  # D joined: measured afresh
