"""The refine scheduler: only the newest job waits; it runs once due, is dropped unrun when
superseded, and its outcome lands on the track."""

from __future__ import annotations

import dataclasses

import numpy as np

from fzascan.pipeline.live import LiveScan, Refined
from fzascan.pipeline.refine import Refinement
from fzascan.service.worker import RefineJob, RefineScheduler, TrackState, WorkerState, due, superseded

from .conftest import result_with, track

FIT = Refinement(distance_mm=203.0, start_mm=200.0, evaluations=9, correlation=0.9)


def job(measured, ran: list[int], tag: int = 1) -> RefineJob:
    def run() -> Refined:
        ran.append(tag)
        return Refined(refinement=FIT, recon=np.zeros((4, 4), np.float32))

    return RefineJob(run, measured, measured.distance_sequence)


def scheduler(current=None) -> tuple[RefineScheduler, TrackState, WorkerState]:
    tracks, state = TrackState(current), WorkerState()
    return RefineScheduler(tracks=tracks, state=state), tracks, state


def test_superseded_and_due_are_decided_by_the_measurement():
    measured = track("X", sequence=3)
    assert not superseded(measured, measured)
    assert superseded(measured, dataclasses.replace(measured, distance_sequence=7))  # moved since
    assert superseded(measured, None)  # the code left
    pair = track("A", "B", sequence=3)
    assert not superseded(pair, None)  # several codes: a newer measurement takes their depths
    assert not due(measured, None) and not due(measured, 2) and due(measured, 3)
    assert due(pair, None)


def test_a_single_codes_job_waits_until_a_frame_re_read_the_code_where_it_was_measured():
    measured = track("X", sequence=3)
    refiner, tracks, state = scheduler(measured)
    ran: list[int] = []
    refiner.submit(job(measured, ran))
    assert refiner.next_job(0.0) is None  # not due: the scene may still move
    # a tracked frame re-reads the measurement: the job is due
    tracks.adopt(LiveScan(result_with("X", path="tracked"), measured))
    pending = refiner.next_job(0.0)
    assert pending is not None and refiner.next_job(0.0) is None  # taken out
    refiner.run(pending)
    current = tracks.current()
    assert ran == [1] and state.refinements == 1
    assert current is not None and current.distance_mm == 203.0 and current.distance_source == "refined"


def test_only_the_newest_job_waits():
    first, newer = track("X", sequence=3), track("X", sequence=5)
    refiner, _, _ = scheduler(newer)
    ran: list[int] = []
    refiner.submit(job(first, ran, 1))
    refiner.submit(job(newer, ran, 2))
    waiting = refiner.take_waiting()
    assert waiting is not None and waiting.measured is newer and refiner.take_waiting() is None


def test_a_superseded_job_is_handed_out_at_once_and_dropped_unrun():
    measured = track("X", sequence=3)
    refiner, tracks, state = scheduler(dataclasses.replace(measured, distance_mm=240.0, distance_sequence=7))
    ran: list[int] = []
    refiner.submit(job(measured, ran))
    pending = refiner.next_job(0.0)  # superseded: not kept waiting for a re-read that never comes
    assert pending is not None
    refiner.run(pending)
    current = tracks.current()
    assert ran == [] and state.refinements_dropped == 1 and state.refinements == 0
    assert current is not None and current.distance_mm == 240.0


def test_a_failing_job_is_contained_and_changes_nothing():
    measured = track("X", sequence=3)
    refiner, tracks, state = scheduler(measured)

    def boom() -> Refined:
        raise RuntimeError("fit failed")

    refiner.run(RefineJob(boom, measured, 3))
    assert tracks.current() == measured and state.refinements == 0 and state.refinements_dropped == 0
