"""FZASCAN_ZONE_MM: act on the code presented, not the poster behind it."""

from __future__ import annotations

import time

import pytest
from pydantic import ValidationError

from fzascan.drivers.base import Frame
from fzascan.pipeline.live import LiveScan
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.service.results import Journal, RepeatTracker
from fzascan.service.schema import Result
from fzascan.service.settings import Settings
from fzascan.service.worker import Captured, Worker, _Outcome
from tests.conftest import qr_frame
from tests.pipeline.test_multicode import two_codes


class NoDriver:
    camera_id = "zone"


def frame(seq: int, payload: str, z: float) -> Frame:
    return Frame(qr_frame(z, 2, "M", payload, seed=200 + seq), seq, float(seq), "zone", "Mono16")


def worker(journal: Journal, zone, repeats: RepeatTracker | None = None) -> Worker:
    return Worker(
        NoDriver(),  # type: ignore[arg-type]
        PRESETS["paper-sim"],
        ScanOptions(keep_images=False, confirm=False),
        journal,
        lambda record: None,
        repeat_window_s=60.0,
        accumulate_frames=1,
        zone_mm=zone,
        repeats=repeats,
        warm_up=False,
    )


def test_a_code_outside_the_zone_is_reported_but_never_new(tmp_path):
    journal = Journal(tmp_path / "j.sqlite3")
    w = worker(journal, (150.0, 260.0))
    poster = w.process(frame(0, "POSTER", 340.0))
    presented = w.process(frame(1, "PAY-1", 220.0))
    poster_again = w.process(frame(2, "POSTER", 340.0))
    # the poster's code brought into the zone later is new: seeing it outside was no sighting
    brought_in = w.process(frame(3, "POSTER", 200.0))
    for record in (poster, presented, poster_again, brought_in):
        assert record is not None
        Result.model_validate(record)
    assert [(c["text"], c["in_zone"], c["new"]) for c in poster["codes"]] == [("POSTER", False, False)]
    assert [(c["text"], c["in_zone"], c["new"]) for c in presented["codes"]] == [("PAY-1", True, True)]
    assert [c["new"] for c in poster_again["codes"]] == [False]
    assert [(c["in_zone"], c["new"]) for c in brought_in["codes"]] == [(True, True)]


def test_each_code_of_a_frame_is_in_or_out_of_the_zone_by_its_own_distance(tmp_path):
    # two codes at 180 and 300 mm, measured per code by the full scan and published through
    # the worker: the frame's distance is the near code's, yet the far one is outside
    pixels, _ = two_codes()
    w = worker(Journal(tmp_path / "j.sqlite3"), (150.0, 260.0))
    with w._take_lock:
        job = w._take(Captured(Frame(pixels, 0, 0.0, "zone", "Mono16"), time.time(), time.monotonic()))
    assert job.pixels is not None and job.camera is not None
    result = scan(job.pixels, job.camera, job.options)
    record = w._finish(_Outcome(job, scan=LiveScan(result, None)))
    assert record is not None
    Result.model_validate(record)
    assert 150.0 <= record["distance_mm"] <= 260.0
    codes = {c["text"]: (c["in_zone"], c["new"]) for c in record["codes"]}
    assert codes == {"NEAR-CODE": (True, True), "FAR-CODE": (False, False)}


def test_without_a_zone_every_code_is_in_it(tmp_path):
    w = worker(Journal(tmp_path / "j.sqlite3"), None)
    record = w.process(frame(0, "ANY", 340.0))
    assert record is not None and [(c["in_zone"], c["new"]) for c in record["codes"]] == [(True, True)]


def test_a_restart_does_not_count_out_of_zone_codes_as_seen(tmp_path):
    path = tmp_path / "j.sqlite3"
    first = worker(Journal(path), (150.0, 260.0))
    first.process(frame(0, "POSTER", 340.0))
    first.process(frame(1, "PAY-2", 220.0))
    first.journal.close()
    journal = Journal(path)
    again = worker(journal, (150.0, 260.0), RepeatTracker.from_journal(journal, 60.0))
    pay = again.process(frame(2, "PAY-2", 220.0))
    poster = again.process(frame(3, "POSTER", 220.0))
    assert pay is not None and [c["new"] for c in pay["codes"]] == [False]  # seen in the zone
    assert poster is not None and [c["new"] for c in poster["codes"]] == [True]  # seen only outside


def test_the_zone_setting_is_parsed_and_checked(monkeypatch):
    monkeypatch.setenv("FZASCAN_ZONE_MM", "150, 260")
    monkeypatch.setenv("FZASCAN_SOURCE", "x")
    assert Settings().zone_mm == (150.0, 260.0)
    for bad in ("260,150", "150", "a,b", "-5,100"):
        monkeypatch.setenv("FZASCAN_ZONE_MM", bad)
        with pytest.raises((ValidationError, ValueError)):
            Settings()
