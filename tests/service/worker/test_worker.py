"""The composed worker: one path for streams and ``process()``, frame hooks registered at
construction, a failed scan never blocks later frames, threads joined by reference."""

from __future__ import annotations

import pytest

from fzascan.drivers.base import Driver, Frame
from fzascan.service.results import Journal
from fzascan.service.settings import Settings
from fzascan.service.worker import Worker, WorkerOptions
from fzascan.service.worker import core as core_module

from .conftest import CAM, OPTIONS, ListDriver, frame, wait_for


def make(tmp_path, driver, published: list, **kw) -> Worker:
    hooks = kw.pop("frame_hooks", ())
    return Worker(
        driver=driver,
        camera=CAM,
        scan_options=OPTIONS,
        journal=Journal(tmp_path / "j.sqlite3"),
        publish=published.append,
        worker_options=WorkerOptions(warm_up=False, **kw),
        frame_hooks=hooks,
    )


def test_worker_options_come_from_the_service_settings(tmp_path):
    settings = Settings(
        driver="replay", source=tmp_path, replay_lossless=True, scan_workers=3, zone_mm=(100, 300)
    )
    options = WorkerOptions.from_settings(settings)
    assert options.lossless and options.scan_workers == 3 and options.zone_mm == (100.0, 300.0)
    assert not WorkerOptions.from_settings(settings.model_copy(update={"driver": "sim"})).lossless
    with pytest.raises(ValueError):
        WorkerOptions(scan_workers=0)


def test_process_journals_and_publishes_through_the_outbox(tmp_path):
    published: list = []
    worker = make(tmp_path, ListDriver([]), published)
    records = [worker.process(frame(i)) for i in range(2)]
    assert [r["id"] for r in records if r is not None] == [1, 2]
    assert published == records and worker.outbox.outstanding() == 0
    assert worker.state.frames_scanned == 2 and worker.state.paths == {"blank": 2}


def test_a_frame_that_cannot_be_scanned_is_counted_and_the_next_one_still_leaves(tmp_path):
    import numpy as np

    published: list = []
    worker = make(tmp_path, ListDriver([]), published)
    assert worker.process(frame(0, np.zeros((0, 0), np.float32))) is None
    assert worker.state.scan_errors == 1 and worker.state.last_error is not None
    record = worker.process(frame(1))
    assert record is not None and record["frame"]["sequence"] == 1


@pytest.mark.filterwarnings("ignore::pytest.PytestUnhandledThreadExceptionWarning")  # dies on purpose
def test_a_scan_thread_that_dies_still_releases_its_ticket(tmp_path, monkeypatch):
    scan_taken = core_module.scan_taken

    def dies_on_the_first(taken, live):
        if taken.captured.frame.sequence == 0:
            raise SystemExit("scan thread ends")  # no ``except Exception`` catches it
        return scan_taken(taken, live)

    monkeypatch.setattr(core_module, "scan_taken", dies_on_the_first)
    published: list = []
    driver = ListDriver([frame(i) for i in range(3)], end=False)
    worker = make(tmp_path, driver, published, scan_workers=2, lossless=True)
    worker.start()
    try:
        wait_for(lambda: len(published) == 2)
    finally:
        worker.stop()
    assert [r["frame"]["sequence"] for r in published] == [1, 2]
    assert worker.state.scan_errors == 1  # the lost frame is counted, not waited for


def test_a_stream_runs_hooks_on_the_capture_thread_and_stop_joins_every_thread(tmp_path):
    import threading

    seen: list[tuple[int, str]] = []

    def hook(raw: Frame, driver: Driver) -> None:
        seen.append((raw.sequence, threading.current_thread().name))

    def broken(raw: Frame, driver: Driver) -> None:
        raise RuntimeError("no control")

    published: list = []
    driver = ListDriver([frame(i) for i in range(3)], end=False)
    worker = make(tmp_path, driver, published, scan_workers=2, lossless=True, frame_hooks=[hook, broken])
    worker.start()
    try:
        wait_for(lambda: len(published) == 3)
    finally:
        worker.stop()
    assert [r["frame"]["sequence"] for r in published] == [0, 1, 2]
    assert seen == [(i, "fzascan-capture") for i in range(3)]
    assert worker.state.hook_errors == 3
    names = [t.name for t in worker.threads()]
    assert names == [
        "fzascan-capture",
        "fzascan-scan-0",
        "fzascan-scan-1",
        "fzascan-publish",
        "fzascan-refine",
    ]
    assert not any(worker.threads_alive().values()) and worker.state.state == "stopped"


def test_a_frame_the_exposure_loop_calls_unusable_is_counted_not_scanned_and_the_track_stands(tmp_path):
    from prometheus_client import CollectorRegistry, generate_latest

    from fzascan.service.exposure import FrameLight

    from .conftest import track

    published: list = []
    worker = make(tmp_path, ListDriver([]), published)
    registry = CollectorRegistry()
    worker.register_metrics(registry)
    worker.tracks.reset(track("X"))
    assert worker.process(frame(0), notes=[FrameLight(sequence=0, unusable="clipped")]) is None
    assert worker.process(frame(1), notes=[FrameLight(sequence=1, unusable="off-band")]) is None
    assert worker.process(frame(2), notes=[FrameLight(sequence=2, unusable="clipped")]) is None
    assert published == [] and worker.state.frames_scanned == 0 and worker.state.scan_errors == 0
    assert worker.state.frames_skipped == {"clipped": 2, "off-band": 1}
    current = worker.tracks.current()
    assert current is not None and current.texts == {"X"}  # a skipped frame says nothing of the code
    text = generate_latest(registry).decode()
    assert 'fzascan_frames_skipped_total{reason="clipped"} 2.0' in text
    assert 'fzascan_frames_skipped_total{reason="off-band"} 1.0' in text
    record = worker.process(frame(3), notes=[FrameLight(sequence=3)])
    assert record is not None and record["frame"]["sequence"] == 3 and worker.state.frames_scanned == 1
