"""The worker's threads: warm before capture, two frames in flight, results in frame order."""

from __future__ import annotations

import threading
import time

import numpy as np

from fzascan.drivers.base import DriverStats, Frame, FrameTimeout
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions
from fzascan.service.results import Journal
from fzascan.service.worker import Worker, WorkerOptions, bin_for_scan, warm_up_frame
from tests.conftest import qr_frame

CAM = PRESETS["paper-sim"]


class ListDriver:
    """Frames from a list, as fast as they are asked for; ``start`` can be held back."""

    camera_id = "list"

    def __init__(self, frames: list[np.ndarray], hold_start: threading.Event | None = None) -> None:
        self.frames = frames
        self.stats = DriverStats()
        self.hold_start = hold_start
        self.started_after_warm_up: bool | None = None
        self.worker: Worker | None = None
        self.finished = threading.Event()  # set by the test before it stops the worker
        self._next = 0

    def open(self) -> None: ...
    def close(self) -> None: ...
    def stop(self) -> None: ...

    def start(self) -> None:
        assert self.worker is not None
        self.started_after_warm_up = self.worker.state.warm_up_s is not None
        if self.hold_start is not None:
            self.hold_start.wait(30)

    def read(self, timeout_s: float) -> Frame:
        if self._next >= len(self.frames):
            self.finished.wait(timeout_s)  # as a camera that shows nothing more
            raise FrameTimeout("no more frames")
        pixels = self.frames[self._next]
        self._next += 1
        return Frame(pixels, self._next - 1, time.monotonic(), self.camera_id, "Mono16")


def wait_for(cond, timeout: float = 60.0) -> None:
    t_end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < t_end, "timed out"
        time.sleep(0.02)


def make_worker(driver: ListDriver, tmp_path, published: list, camera=CAM, **kw) -> Worker:
    worker = Worker(
        driver=driver,  # type: ignore[arg-type]
        camera=camera,
        scan_options=ScanOptions(keep_images=False, confirm=False),
        journal=Journal(tmp_path / "j.sqlite3"),
        publish=published.append,
        worker_options=WorkerOptions(**kw),
    )
    driver.worker = worker
    return worker


def test_two_scan_threads_publish_in_frame_order_with_monotonic_ids(tmp_path):
    """Slow frames (a new code each: focus search, ADMM) alternate with blank ones (ended after
    the transform), so the second thread finishes before the first: results must still
    leave in frame order."""
    codes = [qr_frame(180.0 + 30 * i, 2, "M", f"ORDER-{i}", seed=60 + i) for i in range(4)]
    blank = np.full(codes[0].shape, float(codes[0].mean()), np.float32)
    frames = []
    for i, code in enumerate(codes):
        noise = np.random.default_rng(i).normal(0, 0.5, blank.shape).astype(np.float32)
        frames += [code, blank + noise]
    published: list = []
    driver = ListDriver(frames)
    worker = make_worker(driver, tmp_path, published, scan_workers=2, lossless=True, accumulate_frames=1)
    worker.start()
    try:
        wait_for(lambda: len(published) == len(frames))
    finally:
        driver.finished.set()
        worker.stop()
    assert [r["frame"]["sequence"] for r in published] == list(range(len(frames)))
    assert [r["id"] for r in published] == list(range(1, len(frames) + 1))
    texts = [[c["text"] for c in r["codes"]] for r in published]
    assert texts == [t for i in range(4) for t in ([f"ORDER-{i}"], [])]
    assert worker.state.max_in_flight == 2  # both threads scanned at once
    assert worker.state.paths.get("blank") == 4
    assert all(r["latency_ms"] > 0 for r in published)
    assert [r["frame"]["captured_s"] for r in published] == sorted(
        r["frame"]["captured_s"] for r in published
    )


def test_health_says_starting_until_warm_and_capture_waits_for_it(tmp_path):
    hold = threading.Event()
    published: list = []
    driver = ListDriver([qr_frame(250.0, 2, "M", "WARM", seed=70)], hold_start=hold)
    worker = make_worker(driver, tmp_path, published, read_timeout_s=60.0)
    worker.start()
    try:
        wait_for(lambda: driver.started_after_warm_up is not None)
        # the driver is started only once every scan thread is warm; until it runs, starting
        assert driver.started_after_warm_up is True and worker.state.state == "starting"
        assert worker.state.frames_captured == 0
        hold.set()
        wait_for(lambda: len(published) == 1)
        assert worker.state.state == "running"
        assert [c["text"] for c in published[0]["codes"]] == ["WARM"]
        # warm: the first frame's scan did not pay for compiling, plans or decoder set-up
        alive = worker.threads_alive()
        assert alive and all(alive.values()), alive
    finally:
        hold.set()
        driver.finished.set()
        worker.stop()
    assert not any(worker.threads_alive().values())


def test_a_still_code_is_tracked_and_its_distance_refined_off_the_critical_path(tmp_path):
    frames = [qr_frame(230.0, 3, "M", "TRACK", seed=80 + s) for s in range(8)]
    published: list = []
    driver = ListDriver(frames)
    worker = make_worker(driver, tmp_path, published, scan_workers=1, lossless=True, accumulate_frames=4)
    worker.start()
    try:
        wait_for(lambda: len(published) == len(frames))
    finally:
        driver.finished.set()
        worker.stop()
    assert all([c["text"] for c in r["codes"]] == ["TRACK"] for r in published)
    paths = [r["live"]["path"] for r in published]
    assert paths[0] in ("bp", "early", "full") and "tracked" in paths[1:]
    assert worker.state.refinements >= 1
    refined = [r for r in published if r["live"]["path"] == "tracked" and r["distance_source"] == "tracked"]
    assert refined, paths
    # after the fit landed, the tracked distance is the shadow fit's, not the focus search's
    last = published[-1]
    assert abs(last["distance_mm"] - 230.0) / 230.0 < 0.01


def test_a_frame_the_camera_binned_is_scanned_at_its_coarser_pitch(tmp_path):
    """A 2x2-binned frame (or a Bayer plane) has pixels twice the sensor's pitch: the worker
    models the optics at that pitch (``Frame.sensor_binning``), or the distance is wrong."""
    import dataclasses

    from fzascan.pipeline.scan import bin_frame
    from fzascan.pipeline.sim import qr_scene, render

    fine = dataclasses.replace(CAM, pitch_mm=CAM.pitch_mm / 2, shape=(1024, 1024), name="paper-sim/2")
    scene = qr_scene(
        "BINNED",
        240.0,
        version=3,
        camera=fine,
        effects=[{"name": "gaussian_noise", "snr_db": 25}],
        seed=4,
    )
    binned = bin_frame(render(scene)[0], 2)  # what the camera's own 2x2 binning delivers

    class BinnedDriver(ListDriver):
        def read(self, timeout_s: float) -> Frame:
            frame = super().read(timeout_s)
            return dataclasses.replace(frame, sensor_binning=2)

    published: list = []
    driver = BinnedDriver([binned])
    # the sensor's own camera model: the frame says how it was binned
    worker = make_worker(driver, tmp_path, published, camera=fine, read_timeout_s=60.0, warm_up=False)
    worker.start()
    try:
        wait_for(lambda: len(published) == 1)
    finally:
        driver.finished.set()
        worker.stop()
    record = published[0]
    assert [c["text"] for c in record["codes"]] == ["BINNED"]
    assert abs(record["distance_mm"] - 240.0) / 240.0 < 0.05


def _nice(tid: int) -> int:
    """A thread's niceness from /proc (field 19 of its stat, after the parenthesised name)."""
    with open(f"/proc/self/task/{tid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])


def test_the_refinement_thread_yields_the_cores_to_the_scan_threads(tmp_path):
    import os

    from fzascan.service.worker import REFINE_NICE

    if not os.path.isdir("/proc/self/task"):
        import pytest

        pytest.skip("per-thread priorities are Linux's")
    published: list = []
    driver = ListDriver([qr_frame(250.0, 2, "M", "NICE", seed=71)])
    worker = make_worker(driver, tmp_path, published)
    worker.start()
    try:
        wait_for(lambda: len(published) == 1)
        threads = {t.name: t.native_id for t in worker.threads() if t.is_alive()}
        base = _nice(threads["fzascan-scan-0"])
        assert _nice(threads["fzascan-scan-1"]) == base
        assert _nice(threads["fzascan-refine"]) == min(19, base + REFINE_NICE)
    finally:
        driver.finished.set()
        worker.stop()


def test_a_refinement_whose_measurement_was_replaced_is_dropped_unrun(tmp_path):
    import dataclasses

    from fzascan.pipeline.live import Refined, Track
    from fzascan.pipeline.refine import Refinement
    from fzascan.service.worker import RefineJob

    published: list = []
    worker = make_worker(ListDriver([]), tmp_path, published)
    measured = Track(
        texts=frozenset({"X"}),
        distance_mm=200.0,
        distance_source="focus",
        distance_sequence=3,
        focus_distance_mm=200.0,
    )
    fit = Refinement(distance_mm=203.0, start_mm=200.0, evaluations=9, correlation=0.9)
    ran: list[int] = []

    def job() -> Refined:
        ran.append(1)
        return Refined(refinement=fit, recon=np.zeros((4, 4), np.float32))

    worker.tracks.reset(dataclasses.replace(measured, distance_mm=240.0, distance_sequence=7))  # moved since
    worker.refiner.run(RefineJob(job, measured, 3))
    current = worker.tracks.current()
    assert (
        ran == []
        and worker.state.refinements_dropped == 1
        and current is not None
        and current.distance_mm == 240.0
    )
    worker.tracks.reset(None)  # the code left
    worker.refiner.run(RefineJob(job, measured, 3))
    assert ran == [] and worker.state.refinements_dropped == 2
    worker.tracks.reset(measured)  # still the measurement: the job runs and lands
    worker.refiner.run(RefineJob(job, measured, 3))
    current = worker.tracks.current()
    assert (
        ran == [1] and worker.state.refinements == 1 and current is not None and current.distance_mm == 203.0
    )
    # several codes: the job runs even when replaced (a newer measurement of the same still
    # scene takes its per-code distances, pipeline.live.refined_track)
    pair = Track(
        texts=frozenset({"A", "B"}),
        distance_mm=200.0,
        distance_source="focus",
        distance_sequence=3,
        focus_distance_mm=200.0,
    )
    worker.tracks.reset(dataclasses.replace(pair, distance_sequence=9))
    worker.refiner.run(RefineJob(job, pair, 3))
    assert ran == [1, 1]


def test_a_moving_codes_fit_waits_until_the_scene_is_still(tmp_path):
    """While a code moves in depth every frame is measured afresh, and a fit of any of them
    would be stale before it lands: the fit runs once a frame re-read the code where it was
    measured, so exactly one runs here (the still tail's), and it lands."""
    moving = [qr_frame(z, 3, "M", "MOVING", seed=120 + i) for i, z in enumerate((190.0, 210.0, 232.0, 256.0))]
    still = [qr_frame(256.0, 3, "M", "MOVING", seed=130 + s) for s in range(4)]
    published: list = []
    driver = ListDriver(moving + still)
    worker = make_worker(driver, tmp_path, published, scan_workers=1, lossless=True, accumulate_frames=1)
    worker.start()
    try:
        wait_for(lambda: len(published) == len(moving) + len(still))
        wait_for(lambda: worker.state.refinements > 0)
    finally:
        driver.finished.set()
        worker.stop()
    paths = [r["live"]["path"] for r in published]
    assert all(p != "tracked" for p in paths[: len(moving)]), paths
    assert "tracked" in paths[len(moving) :], paths
    assert worker.state.refinements == 1


def test_the_warm_up_frame_has_the_size_and_pitch_a_binned_camera_frame_is_scanned_at(tmp_path):
    """Rendered at the binned pitch (a full DFM frame would take seconds to simulate), the
    warm-up frame has exactly the shape and camera of a real frame after take-time binning,
    and it decodes, so warm-up walks every stage."""
    from fzascan.pipeline.live import LiveOptions, scan_live

    dfm = PRESETS["dfm37ux178"]
    worker = make_worker(ListDriver([]), tmp_path, [], camera=dfm)
    warm = warm_up_frame(dfm, worker.options)
    assert warm is not None
    pixels, camera = warm
    full = np.zeros(dfm.shape, np.float32)
    binned, live_camera, factor, options = bin_for_scan(full, dfm, worker.options)
    assert factor > 1 and pixels.shape == binned.shape and camera == live_camera
    scanned = scan_live(pixels, camera, options, live=LiveOptions(), track=None, moved=True).result
    assert [c.text for c in scanned.codes] == ["FZASCAN WARM-UP"]
