"""The live paths (pipeline.live) against the full scan on a recorded sequence."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from fzascan.pipeline.accumulate import FrameAccumulator
from fzascan.pipeline.live import (
    LiveOptions,
    LiveScan,
    Refined,
    Track,
    next_track,
    refined_track,
    scan_live,
    stems_from,
    superseded,
)
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.refine import Refinement
from fzascan.pipeline.scan import ScanOptions, scan
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]
OPTIONS = ScanOptions(keep_images=False, confirm=False)


def blank_frame(seed: int, like: np.ndarray) -> np.ndarray:
    """No code in view: the level of a code frame and sensor noise of the same strength."""
    rng = np.random.default_rng(seed)
    return np.full(like.shape, float(like.mean())) + rng.normal(0.0, 0.02 * float(like.std()), like.shape)


def sequence() -> list[tuple[np.ndarray, str | None, float | None]]:
    """blank, code A still, A moved in depth, code B still, blank (fresh noise each frame)."""
    a = qr_frame(200.0, 3, "M", "LIVE-A", seed=11)
    frames: list[tuple[np.ndarray, str | None, float | None]] = []
    frames += [(blank_frame(s, a), None, None) for s in range(2)]
    frames += [(qr_frame(200.0, 3, "M", "LIVE-A", seed=20 + s), "LIVE-A", 200.0) for s in range(4)]
    frames += [(qr_frame(240.0, 3, "M", "LIVE-A", seed=30 + s), "LIVE-A", 240.0) for s in range(2)]
    frames += [(qr_frame(300.0, 4, "Q", "LIVE-B", seed=40 + s), "LIVE-B", 300.0) for s in range(3)]
    frames += [(blank_frame(50 + s, a), None, None) for s in range(2)]
    return frames


def run_live(frames, live: LiveOptions | None = None) -> list[tuple[LiveScan, np.ndarray]]:
    """Frames in order through the accumulator and the live paths, the track carried as the
    service's worker carries it, each refinement applied before the next frame."""
    acc = FrameAccumulator(4, 1.5)
    track: Track | None = None
    out = []
    for seq, (frame, _, _) in enumerate(frames):
        stack = acc.add(frame)
        pixels = np.array(stack.frame)
        moved = stack.motion is None or stack.reset is not None
        result = scan_live(
            pixels, CAM, OPTIONS, live=live or LiveOptions(), track=track, moved=moved, sequence=seq
        )
        track = next_track(track, result)
        if result.refine is not None and result.track is not None:
            track = refined_track(track, measured=result.track, refined=result.refine(), sequence=seq)
        out.append((result, pixels))
    return out


@pytest.fixture(scope="module")
def live_run():
    frames = sequence()
    return frames, run_live(frames)


def test_live_paths_give_the_full_scans_codes_on_a_recorded_sequence(live_run):
    frames, results = live_run
    for (_frame, truth, _), (live, pixels) in zip(frames, results, strict=True):
        full = scan(pixels, CAM, OPTIONS)
        live_texts = {c.text for c in live.result.codes}
        assert live_texts == {c.text for c in full.codes}, (live.result.path, truth)
        assert live_texts == (set() if truth is None else {truth})


def test_each_kind_of_frame_takes_its_path(live_run):
    _frames, results = live_run
    paths = [live.result.path for live, _ in results]
    # blank frames end after the transform; the first frame of a code is found by the focus
    # search (decoded on the back propagation or after ADMM); still frames re-read the track
    assert paths[:2] == ["blank", "blank"] and paths[-2:] == ["blank", "blank"]
    assert paths[2] in ("bp", "early", "full") and paths[3:6] == ["tracked"] * 3
    assert paths[6] in ("bp", "early", "full")  # moved in depth: focused afresh near the old distance
    assert paths[8] in ("bp", "early", "full") and "tracked" in paths[9:11]
    for live, _ in results:
        if live.result.path == "blank":
            assert live.track is None and live.result.focus.planes_evaluated == 0
            assert set(live.result.timings_ms) == {"bin", "flicker", "fft", "total"}


def test_tracked_results_carry_the_refined_distance(live_run):
    frames, results = live_run
    for (_, truth, z_true), (live, _) in zip(frames, results, strict=True):
        r = live.result
        if truth is None:
            assert r.distance_source == "none"
            continue
        assert r.distance_source in ("focus", "tracked")
        # the focus search's peak sits a few per cent off (this v3 code at 240 mm: +3.5 %, as
        # in the full scan's search); a tracked frame carries the shadow fit of the code's
        # first frame, to the full scan's precision
        assert abs(r.distance_mm - z_true) / z_true < (0.05 if r.distance_source == "focus" else 0.01)
    tracked = [live.result for live, _ in results if live.result.path == "tracked"]
    assert tracked and all(r.quality.admm_iterations <= LiveOptions().tracked_iterations for r in tracked)


def test_the_moved_code_is_refocused_not_carried(live_run):
    """A code that moved in depth is measured again: its result is not the old distance."""
    _frames, results = live_run
    moved = results[6][0].result
    assert moved.path in ("bp", "early", "full") and abs(moved.distance_mm - 240.0) / 240.0 < 0.05
    assert abs(results[5][0].result.distance_mm - 200.0) / 200.0 < 0.01  # the track before it


def test_a_job_is_superseded_where_the_track_would_discard_its_fit():
    """The worker drops a single code's job unrun where :func:`superseded` says so: exactly
    where the track no longer stems from the job's measurement, which :func:`refined_track`
    then leaves as it is; a job of several codes is never dropped (a newer measurement of the
    same still scene takes its distances)."""
    measured = Track(
        texts=frozenset({"X"}),
        distance_mm=200.0,
        distance_source="focus",
        distance_sequence=3,
        focus_distance_mm=200.0,
    )
    newer = dataclasses.replace(measured, distance_mm=240.0, distance_sequence=7, focus_distance_mm=240.0)
    fit = Refinement(distance_mm=201.0, start_mm=200.0, evaluations=9, correlation=0.9)
    refined = Refined(refinement=fit, recon=np.zeros((4, 4), np.float32))
    for current in (measured, newer, None):
        dropped = superseded(measured, current)
        assert dropped is (not stems_from(current, measured))
        landed = refined_track(current, measured=measured, refined=refined, sequence=3)
        assert (landed is current) is dropped
    pair = dataclasses.replace(measured, texts=frozenset({"A", "B"}))
    assert not superseded(pair, None) and not superseded(pair, dataclasses.replace(newer, texts=pair.texts))


def test_a_stale_refinement_does_not_overwrite_a_newer_measurement():
    old = Track(
        texts=frozenset({"X"}),
        distance_mm=200.0,
        distance_source="focus",
        distance_sequence=3,
        focus_distance_mm=200.0,
    )
    new = Track(
        texts=frozenset({"X"}),
        distance_mm=240.0,
        distance_source="focus",
        distance_sequence=7,
        focus_distance_mm=240.0,
    )
    recon = np.zeros((4, 4), np.float32)
    fit = Refinement(distance_mm=201.0, start_mm=200.0, evaluations=9, correlation=0.9)
    # frame 3's fit after frame 7's focus
    assert refined_track(new, measured=old, refined=Refined(refinement=fit, recon=recon), sequence=3) is new
    adopted = refined_track(old, measured=old, refined=Refined(refinement=fit, recon=recon), sequence=3)
    assert adopted is not None and adopted.distance_mm == 201.0 and adopted.distance_source == "refined"
    assert adopted.recon is recon  # a track decoded on its back propagation takes the job's image
    rejected = refined_track(
        old,
        measured=old,
        refined=Refined(refinement=dataclasses.replace(fit, accepted=False), recon=recon),
        sequence=3,
    )
    assert rejected is not None and rejected.distance_mm == 200.0
    assert refined_track(None, measured=old, refined=Refined(refinement=fit, recon=recon), sequence=3) is None


def test_noise_only_frames_never_decode_at_any_level():
    like = qr_frame(250.0, 2, "M", "ref", seed=3)
    for seed, scale in enumerate((0.0, 1e-3, 0.05, 1.0, 5.0)):
        frame = blank_frame(100 + seed, like) if scale else np.full(like.shape, 500.0)
        if scale:
            frame = float(like.mean()) + (frame - float(like.mean())) * scale / 0.02
        result = scan_live(
            frame, CAM, OPTIONS, live=LiveOptions(), track=None, moved=True, sequence=seed
        ).result
        assert result.codes == [] and np.isfinite(result.distance_mm)


def test_a_lost_code_drops_the_track_and_a_wrong_track_is_not_reported():
    """A tracked text the frame does not show is never reported: the frame is scanned afresh."""
    frame = qr_frame(220.0, 2, "M", "REAL", seed=5)
    ghost = Track(
        texts=frozenset({"GHOST"}),
        distance_mm=220.0,
        distance_source="refined",
        distance_sequence=0,
        focus_distance_mm=220.0,
    )
    result = scan_live(frame, CAM, OPTIONS, live=LiveOptions(), track=ghost, moved=False, sequence=1)
    assert [c.text for c in result.result.codes] == ["REAL"]
    assert result.result.path in ("bp", "early", "full") and result.track is not None
    assert result.track.texts == {"REAL"}


def test_the_depth_check_sees_a_code_that_moved_in_depth():
    """The frame-difference motion test hardly sees depth; the three-plane check does."""
    from fzascan.pipeline.live import still_in_focus
    from fzascan.pipeline.scan import focus_prepared, prepare

    here = prepare(qr_frame(250.0, 3, "M", "DEPTH", seed=90), CAM, OPTIONS)
    found = focus_prepared(here, OPTIONS, None).distance_mm
    assert still_in_focus(here, OPTIONS.metric, focus_mm=found, step=0.02)
    moved = prepare(qr_frame(275.0, 3, "M", "DEPTH", seed=91), CAM, OPTIONS)
    assert not still_in_focus(moved, OPTIONS.metric, focus_mm=found, step=0.02)
    nearer = prepare(qr_frame(225.0, 3, "M", "DEPTH", seed=92), CAM, OPTIONS)
    assert not still_in_focus(nearer, OPTIONS.metric, focus_mm=found, step=0.02)


def test_the_cross_check_runs_in_the_job_and_reaches_the_tracked_results():
    options = ScanOptions(keep_images=False, confirm=True)
    frames = [qr_frame(260.0, 2, "M", "CHECKED", seed=95 + s) for s in range(2)]
    first = scan_live(frames[0], CAM, options, live=LiveOptions(), track=None, moved=True, sequence=0)
    assert first.refine is not None and first.track is not None
    assert all(c.confirmed_by == () for c in first.result.codes)  # not on the critical path
    refined = first.refine()
    assert refined.confirmed and set(refined.confirmed[0].confirmed_by) >= {"wechat"}
    track = refined_track(first.track, measured=first.track, refined=refined, sequence=0)
    assert track is not None
    second = scan_live(frames[1], CAM, options, live=LiveOptions(), track=track, moved=False, sequence=1)
    assert second.result.path == "tracked"
    assert second.result.codes[0].confirmed_by == refined.confirmed[0].confirmed_by


def test_an_early_read_is_the_full_solve_stopped_and_its_job_finishes_it():
    """A new code decoded after ``early_iterations``: the same code as the full scan, and the
    job the shadow fit runs in resumes that very solve, so the fit sees the full scan's image."""
    frame = qr_frame(230.0, 3, "M", "EARLY", seed=61)
    early = scan_live(
        frame, CAM, OPTIONS, live=LiveOptions(backprop_first=False), track=None, moved=True, sequence=0
    )
    full = scan_live(
        frame,
        CAM,
        OPTIONS,
        live=LiveOptions(backprop_first=False, early_iterations=0),
        track=None,
        moved=True,
        sequence=0,
    )
    assert early.result.path == "early" and full.result.path == "full"
    assert [c.text for c in early.result.codes] == [c.text for c in full.result.codes] == ["EARLY"]
    assert early.result.quality.admm_iterations == LiveOptions().early_iterations
    assert full.result.quality.admm_iterations == OPTIONS.admm.iterations
    assert early.refine is not None and full.track is not None and full.track.recon is not None
    refined = early.refine()
    assert np.array_equal(refined.recon, full.track.recon)
    assert refined.admm_state is not None


def test_a_frame_the_early_read_misses_resumes_to_the_full_solve():
    """Nothing to read (a code drowned in noise five times its signal, the blank test off so
    the frame is focused and solved): the early attempt costs one decode, and the solve goes
    on to the full count, the same bits as a frame solved without the early stop."""
    like = qr_frame(250.0, 2, "M", "ref", seed=3)
    frame = like + np.random.default_rng(1).normal(0.0, 5.0 * float(like.std()), like.shape)
    options = dataclasses.replace(OPTIONS, keep_images=True)
    live = LiveOptions(blank_snr_db=-200.0, backprop_first=False)
    missed = scan_live(frame, CAM, options, live=live, track=None, moved=True, sequence=0).result
    straight = scan_live(
        frame,
        CAM,
        options,
        live=dataclasses.replace(live, early_iterations=0),
        track=None,
        moved=True,
        sequence=0,
    ).result
    assert missed.path == straight.path == "full" and missed.codes == straight.codes == []
    assert "decode_early" in missed.timings_ms and "decode_early" not in straight.timings_ms
    assert missed.quality.admm_iterations == straight.quality.admm_iterations == OPTIONS.admm.iterations
    assert missed.reconstruction is not None and straight.reconstruction is not None
    assert np.array_equal(missed.reconstruction, straight.reconstruction)


def test_tracked_frames_continue_the_previous_frames_solve():
    """The track carries the solve (iterate and multipliers) and each tracked frame hands its
    own on; a track without multipliers (an image from elsewhere) is solved cold for the
    early read's iterations."""
    frames = [qr_frame(240.0, 3, "M", "CONTINUE", seed=70 + s) for s in range(3)]
    first = scan_live(
        frames[0], CAM, OPTIONS, live=LiveOptions(backprop_first=False), track=None, moved=True, sequence=0
    )
    assert first.track is not None and first.track.admm_state is not None
    track = first.track
    for seq, frame in enumerate(frames[1:], start=1):
        live = scan_live(frame, CAM, OPTIONS, live=LiveOptions(), track=track, moved=False, sequence=seq)
        assert live.result.path == "tracked" and live.result.quality.warm_start
        assert live.result.quality.admm_iterations == LiveOptions().tracked_iterations
        nxt = next_track(track, live)
        assert nxt is not None and nxt.recon is not live.result.reconstruction
        assert nxt.admm_state is not None and nxt.admm_state is not track.admm_state
        track = nxt
    bare = dataclasses.replace(track, admm_state=None)
    assert bare.warm_start(frames[0].shape) is None
    again = scan_live(frames[2], CAM, OPTIONS, live=LiveOptions(), track=bare, moved=False, sequence=3).result
    assert again.path == "tracked" and not again.quality.warm_start
    assert again.quality.admm_iterations == LiveOptions().early_iterations
