"""The worker's one-slot mailbox, and lossless replay: a recording whose every frame counts."""

import threading

import numpy as np

from fzascan.drivers.base import Frame
from fzascan.drivers.replay import ReplayDriver
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions
from fzascan.service.results import Journal
from fzascan.service.worker import Mailbox, Worker, WorkerOptions
from tests.service.conftest import PAYLOADS, wait_for


def frame(seq: int) -> Frame:
    return Frame(np.zeros((4, 4), np.uint16), seq, float(seq), "test", "Mono16")


def test_mailbox_keeps_the_newest_and_says_when_it_is_taken():
    box = Mailbox()
    assert box.wait_empty(0.01)
    assert box.put(frame(1)) is False
    assert box.put(frame(2)) is True  # replaced
    assert not box.wait_empty(0.05)
    taker = threading.Timer(0.1, lambda: box.get(1.0))
    taker.start()
    assert box.wait_empty(5.0)  # woken by the get: a timeout returns False (as above)
    taker.join()
    box.put(frame(3))
    box.close()
    assert box.wait_empty(1.0) is False  # closed with a frame in it: not empty, but no wait


def run_replay(recording, tmp_path, lossless: bool) -> Worker:
    published = []
    driver = ReplayDriver(recording, fps=0, loop=False)  # as fast as the files read
    driver.open()
    worker = Worker(
        driver=driver,
        camera=PRESETS["paper-sim"],
        scan_options=ScanOptions(keep_images=False, confirm=False),
        journal=Journal(tmp_path / f"j-{lossless}.sqlite3"),
        publish=published.append,
        worker_options=WorkerOptions(lossless=lossless),
    )
    worker.start()
    try:
        wait_for(
            lambda: (
                worker.state.state == "ended"
                and worker.state.frames_scanned + worker.state.frames_dropped == len(PAYLOADS)
            ),
            timeout=60,
        )
    finally:
        worker.stop()
        driver.close()
    return worker


def test_lossless_replay_scans_every_frame_and_live_keeps_the_newest(recording, tmp_path):
    lossless = run_replay(recording, tmp_path, lossless=True)
    assert lossless.state.frames_captured == len(PAYLOADS)
    assert lossless.state.frames_dropped == 0 and lossless.state.frames_scanned == len(PAYLOADS)
    # the same replay into a live worker: the files read in milliseconds, a scan takes ~0.2 s
    live = run_replay(recording, tmp_path, lossless=False)
    assert live.state.frames_captured == len(PAYLOADS)
    assert live.state.frames_dropped > 0
    assert live.state.frames_scanned == len(PAYLOADS) - live.state.frames_dropped
