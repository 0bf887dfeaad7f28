"""FZASCAN_ZONE_MM: act on the code presented, not the poster behind it."""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from pydantic import ValidationError

from fzascan.bench import harness
from fzascan.drivers.base import Frame
from fzascan.drivers.recording import RecordingWriter
from fzascan.pipeline.live import LiveScan
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.service.results import Journal, RepeatTracker
from fzascan.service.schema import Result
from fzascan.service.settings import Settings
from fzascan.service.worker import Captured, Outcome, Worker, WorkerOptions
from tests.conftest import qr_frame
from tests.pipeline.test_live_multicode import NEAR_MM, TOLERANCE, TRUTH, scene_frame
from tests.pipeline.test_multicode import two_codes
from tests.service.conftest import live, settings_for


class NoDriver:
    camera_id = "zone"


def frame(seq: int, payload: str, z: float) -> Frame:
    return Frame(qr_frame(z, 2, "M", payload, seed=200 + seq), seq, float(seq), "zone", "Mono16")


def worker(journal: Journal, zone, repeats: RepeatTracker | None = None) -> Worker:
    return Worker(
        driver=NoDriver(),  # type: ignore[arg-type]
        camera=PRESETS["paper-sim"],
        scan_options=ScanOptions(keep_images=False, confirm=False),
        journal=journal,
        publish=lambda record: None,
        worker_options=WorkerOptions(repeat_window_s=60.0, accumulate_frames=1, zone_mm=zone, warm_up=False),
        repeats=repeats,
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
    job = w.intake.take(Captured(Frame(pixels, 0, 0.0, "zone", "Mono16"), time.time(), time.monotonic()), 0)
    assert job.pixels is not None and job.camera is not None
    result = scan(job.pixels, job.camera, job.options)
    record = w._publish(Outcome(job, scan=LiveScan(result, None)))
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


def two_code_recording(root: Path, frames: int = 4) -> Path:
    """Two codes side by side at 180 and 300 mm, a fresh noise draw each frame, 0.1 s apart."""
    with RecordingWriter(root, PRESETS["paper-sim"]) as w:
        for i in range(frames):
            w.add(scene_frame(800 + i), 0.1 * i, {"distance_mm": NEAR_MM, "codes": sorted(TRUTH)})
    return root


def _measured(record: dict) -> bool:
    codes = record["codes"]
    return len(codes) == 2 and all(c["distance_mm"] is not None for c in codes)


def results_until_measured(port: int, more: int, timeout_s: float = 180.0) -> list[dict]:
    """Every result from the start until one carries both codes' own distances, and ``more``
    results after it."""

    def enough(out: list[dict]) -> bool:
        first = next((k for k, r in enumerate(out) if _measured(r)), None)
        return first is not None and len(out) > first + more

    out = harness.collect_results(port, enough, timeout_s=timeout_s)
    paths = [(r["live"]["path"], [c["distance_mm"] for c in r["codes"]]) for r in out[-20:]]
    assert enough(out), f"no result with both codes' own distances in {timeout_s} s ({len(out)}): {paths}"
    return out


def test_live_streaming_puts_each_code_in_or_out_of_the_zone_by_its_own_distance(tmp_path):
    # the zone holds the near code (180 mm), not the far one (300 mm), nor the frame's focus
    # between them (about 265 mm): once measured, the frame's distance is the near code's, so
    # a zone read off the frame's distance would take the far code in
    zone = (150.0, 240.0)
    settings = settings_for(
        two_code_recording(tmp_path / "rec"),
        tmp_path,
        zone_mm=zone,
        replay_fps=10.0,
        replay_loop=True,
        repeat_window_s=600.0,
    )
    with live(settings) as server:
        results = results_until_measured(server.port, more=3)
    seen = [
        (
            r["live"]["path"],
            round(r["distance_mm"]),
            [(c["text"], c["distance_mm"], c["in_zone"]) for c in r["codes"]],
        )
        for r in results
    ]
    assert results[0]["codes"] and all(c["distance_mm"] is None for c in results[0]["codes"]), seen
    for record in results:
        Result.model_validate(record)
        codes = {c["text"]: c for c in record["codes"]}
        for c in codes.values():
            if c["distance_mm"] is not None:  # by its own distance, which is the code's
                z = TRUTH[c["text"]]
                assert abs(c["distance_mm"] - z) / z < TOLERANCE, seen
                assert c["in_zone"] is (zone[0] <= z <= zone[1]), seen
            elif len(codes) > 1:  # its own distance pending: not acted on yet
                assert (c["in_zone"], c["new"]) == (False, False), seen
        far = codes.get("FAR-CODE")
        assert far is None or (far["in_zone"], far["new"]) == (False, False), seen  # never new
    measured = [r for r in results if _measured(r)]
    assert len(measured) >= 2, seen
    for record in measured:
        assert zone[0] <= record["distance_mm"] <= zone[1]  # the nearest code's: the far one is not
    # the near code is new exactly once: at its first result placed in the zone
    near_new = [c["new"] for r in results for c in r["codes"] if c["text"] == "NEAR-CODE" and c["in_zone"]]
    assert near_new and near_new[0] is True and not any(near_new[1:]), seen
