"""The intake: binning, accumulation and the track snapshot, fixed when a frame is taken."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.scan import auto_binning
from fzascan.service.exposure import FrameLight
from fzascan.service.worker import Captured, Intake, TrackState, bin_for_scan, binning_factor

from .conftest import CAM, OPTIONS, frame, noise, track


def intake(**kw) -> tuple[Intake, TrackState]:
    tracks = TrackState()
    return Intake(camera=CAM, options=kw.pop("options", OPTIONS), tracks=tracks, **kw), tracks


def captured(seq: int, **kw) -> Captured:
    return Captured(frame(seq, **kw), float(seq), float(seq))


def test_the_binning_factor_is_the_scans_choice_or_the_configured_one_within_the_frame():
    auto = dataclasses.replace(OPTIONS, binning="auto")
    assert binning_factor(CAM, CAM.shape, auto) == max(1, auto_binning(CAM, CAM.shape, auto.z_range_mm[1]))
    assert binning_factor(CAM, CAM.shape, dataclasses.replace(OPTIONS, binning=4)) == 4
    assert binning_factor(CAM, (3, 100), dataclasses.replace(OPTIONS, binning=8)) == 3


def test_binning_for_the_scan_models_the_optics_at_the_binned_pitch():
    raw = np.ones((64, 64), np.float32)
    binned = bin_for_scan(raw, CAM, dataclasses.replace(OPTIONS, binning=2), sensor_binning=2)
    assert binned.pixels.shape == (32, 32) and binned.factor == 2 and binned.options.binning == 1
    assert binned.camera == CAM.binned(2).binned(2)  # the camera's own binning, then the scan's


def test_a_frame_is_given_the_track_and_options_as_they_stand_when_it_is_taken():
    taker, tracks = intake()
    measured = track("X")
    tracks.reset(measured)
    first = taker.take(captured(0), 5)
    assert first.ticket == 5 and first.track is measured and first.error is None
    assert first.camera == CAM and first.binning == 1 and first.pixels is not None
    # a settings change drops the track: the next frame is scanned afresh with the new options
    sweep = dataclasses.replace(OPTIONS, focus="sweep")
    taker.configure(sweep)
    second = taker.take(captured(1), 6)
    assert second.track is None and second.options == sweep and tracks.current() is None


def test_still_frames_accumulate_into_private_copies():
    taker, _ = intake(accumulate_frames=3)
    takes = [taker.take(captured(i), i) for i in range(3)]
    assert [t.stack.frames for t in takes if t.stack is not None] == [1, 2, 3]
    pixels = [t.pixels for t in takes]
    assert all(p is not None for p in pixels)
    assert not np.shares_memory(pixels[1], pixels[2])  # the next frame updates the mean in place


def test_without_accumulation_the_motion_test_still_runs():
    taker, _ = intake(accumulate_frames=1)
    first, second = taker.take(captured(0), 0), taker.take(captured(1), 1)
    assert first.stack is not None and first.stack.motion is None
    assert second.stack is not None and second.stack.frames == 1 and second.stack.motion is not None


def test_configure_replaces_the_accumulator_only_when_it_changes():
    taker, _ = intake(accumulate_frames=2, motion_threshold=1.5)
    accumulator = taker.accumulator
    taker.configure(OPTIONS)
    assert taker.accumulator is accumulator
    taker.configure(OPTIONS, accumulate_frames=4, motion_threshold=2.0)
    assert (taker.accumulator.max_frames, taker.accumulator.threshold) == (4, 2.0)


def test_a_frame_that_cannot_be_scanned_is_taken_with_its_error():
    taker, _ = intake()
    bad = taker.take(captured(3, pixels=np.full((8, 8), np.nan, np.float32)), 9)
    assert bad.ticket == 9 and bad.pixels is None and bad.error is not None and "frame 3" in bad.error


def test_a_frame_exposed_otherwise_goes_on_with_the_accumulation_at_the_means_level():
    taker, _ = intake(accumulate_frames=4)

    def exposed(seq: int, scale: float, exposure_us: float):
        c = captured(seq, pixels=noise(seq) * np.float32(scale))
        return dataclasses.replace(c, frame=dataclasses.replace(c.frame, exposure_us=exposure_us))

    frames = [
        taker.take(exposed(0, 1.0, 1000.0), 0),
        taker.take(exposed(1, 1.0, 1000.0), 1),
        taker.take(exposed(2, 0.05, 50.0), 2),  # the exposure loop stepped down: the same scene
        taker.take(exposed(3, 0.05, 50.0), 3),
    ]
    stacks = [t.stack for t in frames if t.stack is not None]
    assert [s.frames for s in stacks] == [1, 2, 3, 4]
    assert [s.reset for s in stacks] == [None, None, None, None]
    assert stacks[2].light == pytest.approx(0.05, rel=0.01)
    pixels = frames[3].pixels
    assert pixels is not None and float(pixels.mean()) == pytest.approx(1000.0, rel=0.01)


def light(seq: int, **kw) -> Captured:
    c = captured(seq)
    return dataclasses.replace(c, notes=(FrameLight(sequence=seq, **kw),))


def test_a_frame_the_exposure_loop_calls_unusable_is_skipped_and_kept_out_of_the_mean():
    taker, tracks = intake(accumulate_frames=4)
    tracks.reset(track("X"))
    first = taker.take(light(0), 0)
    skipped = taker.take(light(1, unusable="clipped"), 1)
    assert skipped.skipped == "clipped" and skipped.pixels is None and skipped.stack is None
    assert skipped.track is not None and skipped.track.texts == {"X"}
    after = taker.take(light(2), 2)
    assert first.stack is not None and after.stack is not None and after.stack.frames == 2


def test_the_loops_accumulation_deepens_the_configured_one_but_never_turns_it_on():
    taker, _ = intake(accumulate_frames=4)
    counts = [taker.take(light(i, accumulate_frames=8), i).stack.frames for i in range(10)]  # type: ignore[union-attr]
    assert counts == [1, 2, 3, 4, 5, 6, 7, 8, 8, 8]
    assert [taker.take(light(10 + i, accumulate_frames=2), 10 + i).stack.frames for i in range(2)] == [4, 4]  # type: ignore[union-attr]
    off, _ = intake(accumulate_frames=1)
    assert {off.take(light(i, accumulate_frames=8), i).stack.frames for i in range(3)} == {1}  # type: ignore[union-attr]


def test_after_a_change_of_scene_the_track_before_it_is_stale_until_a_later_frame_is_adopted():
    from fzascan.pipeline.live import LiveScan

    from .conftest import result_with

    taker, tracks = intake(accumulate_frames=4)
    tracks.adopt(LiveScan(result_with("A"), track("A")))  # a scan of frame 0 read A
    yy, xx = np.mgrid[0:512, 0:512]
    shown = (1000.0 + 200.0 * np.sin(xx / 3.0) * np.sin(yy / 5.0)).astype(np.float32)
    before = taker.take(captured(1, pixels=shown + noise(1) - 1000.0), 1)
    gone = taker.take(captured(2), 2)  # the code left: the accumulation restarts
    later = taker.take(captured(3), 3)  # still against the new mean, its scan before 2's lands
    assert before.stack is not None and before.stack.reset is None and not before.track_stale
    assert gone.stack is not None and gone.stack.reset == "motion"
    assert later.stack is not None and later.stack.reset is None and later.track_stale
    blank = dataclasses.replace(result_with(), sequence=2)
    tracks.adopt(LiveScan(blank, None))  # the scan of frame 2 lands: nothing there
    assert not taker.take(captured(4), 4).track_stale
