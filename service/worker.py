"""The background worker: capture thread -> one-slot mailbox -> scan threads -> publisher.

Threads and what each owns:

``fzascan-capture``
    First waits until every scan thread is warm (compiled kernels, FFT plans,
    transfer-function caches, each thread's own decoder objects, from a simulated frame of
    the camera's size), then starts the driver: ``state`` is ``starting`` until then, so
    ``/health`` says so and no frame waits behind a cold cache. Then it reads the driver and puts each frame, stamped with the wall and monotonic clocks at
    delivery, in a one-slot mailbox; a newer frame replaces one not yet taken (counted as
    dropped, never silently). In lossless mode it waits for the slot to empty instead.
``fzascan-scan-<i>``
    ``scan_workers`` of them, so that two frames are in flight on two cores (numba kernels,
    the FFTs, OpenCV and zbar release the GIL). Taking a frame is serialised: the frame gets
    a ticket, is folded into the still-scene accumulator, and is given the current track, in
    frame order. Each thread sets its FFT worker count once, when it starts.
``fzascan-publish``
    Takes finished scans in ticket order, so results leave in frame order and the journal's
    ids stay monotonic: updates the track, journals the record (before any client sees it),
    broadcasts it.
``fzascan-refine``
    Fits the decoded code's shadow to refine its distance (:mod:`pipeline.refine`) and, for a
    frame of several codes, measures each code's own distance (:mod:`pipeline.multicode`)
    off the critical path; only the newest job waits. A code's fit runs once a later frame
    re-read it where it was measured (while it moves, every frame is measured afresh), and a
    job whose measurement a newer one replaced is dropped unrun. The thread
    runs at a lower scheduling priority (:data:`REFINE_NICE`), so that on a busy machine
    it takes what the scan threads leave and never delays a frame. The outcome updates the
    track, so the same code's later results carry the refined distance
    (``distance_source``), each code of several its own.

With a zone (``zone_mm``), each code is in or out of it by its own distance where it has one,
else by the frame's; the codes of a frame of several whose own distances have not arrived yet
are reported ``in_zone: false`` (not ``new``) until they do.

Each frame takes the cheapest live path that gives the full scan's answer (see
:mod:`pipeline.live`). Driver faults (timeouts, corrupt frames, a vanished camera) are counted
and shown in the health state; acquisition goes on after recovery. Logs name payloads by
hash unless ``log_payloads`` is set.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from pydantic import ValidationError

from fzascan.drivers.base import (
    CorruptFrame,
    DeviceGone,
    Driver,
    DriverError,
    EndOfStream,
    Frame,
    FrameTimeout,
)
from fzascan.pipeline import kernels
from fzascan.pipeline.accumulate import Accumulated, FrameAccumulator
from fzascan.pipeline.live import LiveOptions, LiveScan, Refined, Track, next_track, refined_track, scan_live
from fzascan.pipeline.operators import set_thread_fft_workers
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import (
    InvalidFrameError,
    ScanOptions,
    ScanResult,
    auto_binning,
    bin_frame,
    check_frame,
)

from .results import Journal, JournalError, RepeatTracker, payload_hash
from .schema import Result

log = logging.getLogger("fzascan.worker")

#: Niceness the refinement thread adds to its own (Linux schedules threads one by one): the
#: scan threads keep the cores while frames arrive; the refinement runs in what they leave.
REFINE_NICE = 10
#: The interpreter's switch interval while a worker runs (seconds; Python's default is 5 ms).
GIL_SWITCH_S = 0.001


def lower_thread_priority(by: int) -> bool:
    """Make the calling thread ``by`` steps nicer (Linux: a thread is its own scheduling
    entity; elsewhere this would change the whole process, so it is not done there); whether
    it was done."""
    if not sys.platform.startswith("linux"):
        return False
    tid = threading.get_native_id()
    try:
        os.setpriority(os.PRIO_PROCESS, tid, os.getpriority(os.PRIO_PROCESS, tid) + by)
    except OSError:
        return False
    return True


@dataclasses.dataclass(frozen=True)
class Captured:
    """A frame as the capture thread received it: wall-clock (``time.time()``) and monotonic
    times of delivery, so latency is measured from the moment the driver handed it over."""

    frame: Frame
    wall_s: float
    mono_s: float


class Mailbox:
    """One slot; ``put`` replaces what is there and says whether it did."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Captured | None = None
        self._closed = False

    def put(self, item: Captured) -> bool:
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify_all()
            return replaced

    def get(self, timeout_s: float) -> Captured | None:
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout_s)
            item, self._item = self._item, None
            self._cond.notify_all()
            return item

    def wait_empty(self, timeout_s: float) -> bool:
        """Wait until the slot has been taken (or the mailbox closed); whether it is empty."""
        with self._cond:
            return (
                self._cond.wait_for(lambda: self._item is None or self._closed, timeout_s)
                and self._item is None
            )

    def close(self) -> None:
        with self._cond:
            self._closed = True
            self._cond.notify_all()


@dataclasses.dataclass
class WorkerState:
    state: str = "starting"  # starting | running | degraded | ended | stopped
    frames_captured: int = 0
    frames_dropped: int = 0
    frames_scanned: int = 0
    scan_errors: int = 0
    journal_errors: int = 0
    last_error: str | None = None
    last_frame_s: float | None = None
    last_result_s: float | None = None
    last_lag_s: float | None = None
    last_scan_ms: float | None = None
    last_latency_ms: float | None = None
    warm_up_s: float | None = None
    refinements: int = 0
    refinements_dropped: int = 0  # jobs whose measurement was replaced before they started
    paths: dict[str, int] = dataclasses.field(default_factory=dict)
    schema_errors: int = 0  # records that did not validate against service.schema.Result
    in_flight: int = 0  # frames being scanned now
    max_in_flight: int = 0


@dataclasses.dataclass
class _Job:
    """A frame taken for scanning, with everything fixed at take time (in frame order)."""

    ticket: int
    captured: Captured
    pixels: np.ndarray | None  # what to scan: the binned frame's running mean, a private copy
    stack: Accumulated | None
    track: Track | None
    options: ScanOptions  # binning=1: the frame is binned at take time
    binning: int = 1  # frame pixels per scanned pixel (a side), binned at take time
    camera: CameraModel | None = None  # the camera at the scanned pixels' pitch
    error: str | None = None  # the frame cannot be scanned (said in the health state)


@dataclasses.dataclass
class _Outcome:
    job: _Job
    scan: LiveScan | None = None
    error: str | None = None
    invalid: bool = False


class Worker:
    def __init__(
        self,
        driver: Driver,
        camera: CameraModel,
        options: ScanOptions,
        journal: Journal,
        publish: Callable[[dict[str, Any]], None],
        repeat_window_s: float = 10.0,
        log_payloads: bool = False,
        read_timeout_s: float = 2.0,
        accumulate_frames: int = 1,
        motion_threshold: float = 1.5,
        lossless: bool = False,
        repeats: RepeatTracker | None = None,
        scan_workers: int = 2,
        live: LiveOptions | None = None,
        warm_up: bool = True,
        zone_mm: tuple[float, float] | None = None,
    ) -> None:
        """``lossless``: capture waits until the previous frame has been taken for scanning, so
        no frame is ever replaced (a replay of a recording for offline analysis or tests; a
        live camera would fall behind the scene, so it keeps only the newest frame).
        ``repeats``: the repeat tracker (for example one restored from the journal, so a
        restart does not mark a payload seen moments ago as new); a fresh one by default.
        ``scan_workers``: frames scanned at once (one per core). ``warm_up``: scan a simulated
        frame in every scan thread before the driver starts. ``zone_mm``: the (min, max)
        distance of codes the kiosk acts on; a code outside it is published with
        ``in_zone: false`` and never counted as seen, so it is never ``new``."""
        if scan_workers < 1:
            raise ValueError(f"scan_workers must be >= 1, got {scan_workers}")
        self.driver = driver
        self.lossless = lossless
        self.camera = camera
        self.options = options
        self.live = live or LiveOptions()
        self.journal = journal
        self.publish = publish
        self.repeats = repeats if repeats is not None else RepeatTracker(repeat_window_s)
        self.log_payloads = log_payloads
        self.read_timeout_s = read_timeout_s
        self.scan_workers = int(scan_workers)
        self.zone_mm = zone_mm
        self.warm_up = warm_up
        self.state = WorkerState()
        self.mailbox = Mailbox()
        self.accumulator = FrameAccumulator(accumulate_frames, motion_threshold)
        self.latest_images: dict[str, np.ndarray] = {}
        self.latest_focus: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._lock = threading.Lock()  # options, accumulator, track, state counters
        self._take_lock = threading.Lock()  # frame order: ticket, accumulation, track snapshot
        self._track: Track | None = None
        self._motion = FrameAccumulator(2, motion_threshold)  # the motion test alone
        self._tickets = 0
        self._done_cond = threading.Condition()
        self._done: dict[int, _Outcome] = {}
        self._next_out = 0
        self._refine_cond = threading.Condition()
        self._refine_job: tuple[Callable[[], Refined], Track, int | None] | None = None
        self._tracked_on: int | None = None  # the measurement the last tracked frame re-read

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start warming up in the background; capture starts once every scan thread is warm.

        The interpreter's switch interval is lowered to :data:`GIL_SWITCH_S` (never raised):
        the scan threads hold the GIL only between their compiled stages, and a thread back
        from an FFT waits up to one interval for the GIL while another runs Python code."""
        if sys.getswitchinterval() > GIL_SWITCH_S:
            sys.setswitchinterval(GIL_SWITCH_S)
        self._spawn(self._startup, "fzascan-capture")

    def _spawn(self, target: Callable[..., None], name: str, *args: Any) -> None:
        t = threading.Thread(target=target, args=args, name=name, daemon=True)
        t.start()
        self._threads.append(t)

    def _startup(self) -> None:
        t0 = time.monotonic()
        try:
            kernels.warm_up()  # compiled once per machine (numba's disk cache), loaded per start
        except Exception:  # the first frames pay for it instead; capture must still start
            log.exception("kernel warm-up failed")
        warm = [threading.Event() for _ in range(self.scan_workers)]
        frame = self._warm_up_frame() if self.warm_up else None
        for i in range(self.scan_workers):
            self._spawn(self._scan_loop, f"fzascan-scan-{i}", frame, warm[i])
        self._spawn(self._publish_loop, "fzascan-publish")
        self._spawn(self._refine_loop, "fzascan-refine")
        for event in warm:
            while not event.wait(0.2):
                if self._stop.is_set():
                    return
        self.state.warm_up_s = round(time.monotonic() - t0, 3)
        if self._stop.is_set():
            return
        try:
            self.driver.start()
        except Exception as exc:  # the health state says why nothing arrives
            self.state.state = "degraded"
            self.state.last_error = f"driver start failed: {type(exc).__name__}: {exc}"
            log.exception("driver start failed")
        else:
            self.state.state = "running"
        log.info("warm in %.2f s; capturing", self.state.warm_up_s)
        self._capture()

    def _warm_up_frame(self) -> tuple[np.ndarray, CameraModel] | None:
        """A simulated frame with one code at the size the scans see (the camera's frame
        binned as at take time), and the camera at that pitch, so the warm-up scan walks every
        stage (focus, decode, ADMM, the shadow fit) on the real array sizes. It is rendered
        at the binned pitch directly: a full DFM frame would cost seconds to simulate, only
        to be binned."""
        from fzascan.pipeline.sim import qr_scene, render

        try:
            with self._lock:
                options = self.options
            camera = self.camera.binned(self._binning_factor(self.camera, self.camera.shape, options))
            z = float(np.sqrt(np.prod(options.z_range_mm)))
            scene = qr_scene(
                "FZASCAN WARM-UP",
                z,
                2,
                "M",
                200.0,
                camera,
                [{"name": "gaussian_noise", "snr_db": 25}],
                1,
            )
            return np.asarray(render(scene)[0], dtype=np.float32), camera
        except Exception:  # a camera the simulator cannot model: warm up on the first frames
            log.exception("no warm-up frame for camera %s", self.camera.name)
            return None

    def _warm_thread(self, warm: tuple[np.ndarray, CameraModel] | None) -> None:
        if warm is None:
            return
        pixels, camera = warm
        with self._lock:
            options = dataclasses.replace(self.options, binning=1)  # rendered at the binned pitch
        try:
            # every path: the full one (all decoders), its job, tracked, then the early or bp one
            cold = dataclasses.replace(self.live, backprop_first=False, early_iterations=0)
            first = scan_live(pixels, camera, options, cold, None, True)
            if first.refine is not None:
                first.refine()
            if first.track is not None:
                scan_live(pixels, camera, options, self.live, first.track, False)
            scan_live(pixels, camera, options, self.live, None, True)
        except Exception:
            log.exception("warm-up scan failed")

    def threads_alive(self) -> dict[str, bool]:
        """Whether each of the worker's threads still runs (name -> alive), for health checks.
        The capture thread ends normally with a recording (``state`` is then ``ended``)."""
        return {t.name: t.is_alive() for t in self._threads}

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self.mailbox.close()
        with self._done_cond:
            self._done_cond.notify_all()
        with self._refine_cond:
            self._refine_cond.notify_all()
        deadline = time.monotonic() + timeout_s
        for t in list(self._threads):
            t.join(max(0.0, deadline - time.monotonic()))
        self.state.state = "stopped"

    def update_options(
        self,
        options: ScanOptions,
        repeat_window_s: float,
        accumulate_frames: int | None = None,
        motion_threshold: float | None = None,
    ) -> None:
        with self._lock:
            self.options = options
            self.repeats.window_s = repeat_window_s
            frames = self.accumulator.max_frames if accumulate_frames is None else accumulate_frames
            threshold = self.accumulator.threshold if motion_threshold is None else motion_threshold
            if (frames, threshold) != (self.accumulator.max_frames, self.accumulator.threshold):
                self.accumulator = FrameAccumulator(frames, threshold)  # a new one starts empty
            self._track = None  # the next frame is scanned afresh with the new settings

    # -- capture ---------------------------------------------------------------------------
    def _capture(self) -> None:
        while not self._stop.is_set():
            if self.lossless and not self.mailbox.wait_empty(0.2):
                continue
            try:
                frame = self.driver.read(self.read_timeout_s)
            except EndOfStream as exc:
                self.state.state = "ended"
                self.state.last_error = str(exc)
                log.info("capture ended: %s", exc)
                return
            except (FrameTimeout, CorruptFrame, DeviceGone, DriverError) as exc:
                self.state.last_error = str(exc)
                self.state.state = "degraded"
                log.warning("capture fault: %s", exc)
                if isinstance(exc, DeviceGone):
                    time.sleep(0.05)  # the driver's backoff paces the retries
                continue
            except Exception as exc:  # a driver bug must not kill the service
                self.state.last_error = f"{type(exc).__name__}: {exc}"
                self.state.state = "degraded"
                log.exception("unexpected capture error")
                time.sleep(0.1)
                continue
            captured = Captured(frame, time.time(), time.monotonic())
            self.state.state = "running"
            self.state.frames_captured += 1
            self.state.last_frame_s = captured.mono_s
            if self.mailbox.put(captured):
                self.state.frames_dropped += 1

    # -- scanning --------------------------------------------------------------------------
    def _take(self, captured: Captured) -> _Job:
        """Ticket, binning, accumulation and track snapshot for one frame; the caller holds
        ``_take_lock`` from the mailbox on, so tickets follow frame order.

        The frame is binned first (to the factor the scan would choose), so that the
        accumulator, its motion test and the private copy each job needs work on the small
        frame: on the full DFM sensor that is 0.25 instead of 6.3 million pixels a pass."""
        ticket = self._tickets
        self._tickets += 1
        with self._lock:
            options, accumulator, track = self.options, self.accumulator, self._track
            if accumulator.max_frames == 1 and self._motion.threshold != accumulator.threshold:
                self._motion = FrameAccumulator(2, accumulator.threshold)
        job = _Job(ticket, captured, None, None, track, options)
        try:
            raw = check_frame(captured.frame.pixels)
            # a frame the camera binned (or a Bayer plane) has coarser pixels than the sensor
            sensor_binning = max(1, int(captured.frame.sensor_binning))
            pixels, job.camera, job.binning, job.options = self._bin(raw, options, sensor_binning)
        except InvalidFrameError as exc:
            job.error = f"frame {captured.frame.sequence}: {exc}"
            return job
        # the running mean of a still scene (the frame itself when accumulation is off or
        # the scene moved); a private copy, since the next frame updates the mean in place
        stack = accumulator.add(pixels)
        job.pixels = stack.frame if stack.frame is pixels else np.array(stack.frame)
        if accumulator.max_frames == 1:
            # no accumulation, but the tracked path still needs the motion test
            probe = self._motion.add(pixels)
            stack = dataclasses.replace(stack, motion=probe.motion, reset=probe.reset)
        job.stack = stack
        return job

    def _bin(
        self, raw: np.ndarray, options: ScanOptions, sensor_binning: int = 1
    ) -> tuple[np.ndarray, CameraModel, int, ScanOptions]:
        """A frame whose pixels span ``sensor_binning`` sensor pixels a side, binned by the
        factor the scan would choose; the camera at the binned pixels' pitch, the factor,
        and the options the scan then takes (its binning done)."""
        sensor = self.camera.binned(sensor_binning)
        factor = self._binning_factor(sensor, (int(raw.shape[0]), int(raw.shape[1])), options)
        return bin_frame(raw, factor), sensor.binned(factor), factor, dataclasses.replace(options, binning=1)

    @staticmethod
    def _binning_factor(sensor: CameraModel, shape: tuple[int, int], options: ScanOptions) -> int:
        """The factor a frame of ``shape`` from ``sensor`` (the camera at the frame's pixel
        pitch) is binned by before it is scanned: the scan's choice (``auto``) or the
        configured one."""
        rows, cols = shape
        factor = (
            auto_binning(sensor, (rows, cols), options.z_range_mm[1])
            if options.binning == "auto"
            else int(options.binning)
        )
        return max(1, min(factor, rows, cols))

    def _scan_job(self, job: _Job) -> _Outcome:
        if job.error is not None or job.pixels is None or job.camera is None:
            return _Outcome(job, error=job.error or "frame not taken", invalid=True)
        stack = job.stack
        # a first frame, a restarted accumulation or no motion test: the scene may have moved
        moved = stack is None or stack.motion is None or stack.reset is not None
        try:
            live = scan_live(
                job.pixels, job.camera, job.options, self.live, job.track, moved, job.captured.frame.sequence
            )
        except InvalidFrameError as exc:
            return _Outcome(job, error=f"frame {job.captured.frame.sequence}: {exc}", invalid=True)
        except Exception as exc:  # keep serving; the fault is in /health
            log.exception("scan failed for frame %s", job.captured.frame.sequence)
            return _Outcome(job, error=f"scan failed: {type(exc).__name__}: {exc}")
        live.result.binning = job.binning  # the binning done here, before the scan (frame pixels)
        return _Outcome(job, scan=live)

    def _scan_loop(self, warm_frame: tuple[np.ndarray, CameraModel] | None, warm: threading.Event) -> None:
        # one FFT worker per scanning thread when several scan at once: set once, here
        set_thread_fft_workers(1 if self.scan_workers > 1 else None)
        self._warm_thread(warm_frame)
        warm.set()
        while not self._stop.is_set():
            with self._take_lock:
                captured = self.mailbox.get(0.2)
                if captured is None:
                    continue
                job = self._take(captured)
            with self._done_cond:  # not the take lock: an idle thread waits on the mailbox in it
                self.state.in_flight += 1
                self.state.max_in_flight = max(self.state.max_in_flight, self.state.in_flight)
            outcome = self._scan_job(job)
            with self._done_cond:
                self.state.in_flight -= 1
                self._done[job.ticket] = outcome
                self._done_cond.notify_all()

    def _scanning(self) -> bool:
        return any(t.is_alive() for t in self._threads if t.name.startswith("fzascan-scan"))

    def _publish_loop(self) -> None:
        while True:
            with self._done_cond:
                while self._next_out not in self._done:
                    # stopping: publish what is scanned, wait for no scan that has ended
                    if self._stop.is_set() and (self._next_out >= self._tickets or not self._scanning()):
                        return
                    self._done_cond.wait(0.2)
                outcome = self._done.pop(self._next_out)
                self._next_out += 1
            try:
                record = self._finish(outcome)
            except Exception as exc:  # never let one record end the publisher
                self.state.scan_errors += 1
                self.state.last_error = f"publish failed: {type(exc).__name__}: {exc}"
                log.exception("publishing frame %s failed", outcome.job.captured.frame.sequence)
                continue
            if record is not None:
                try:
                    self.publish(record)
                except Exception:
                    log.exception("broadcast of result %s failed", record.get("id"))

    def process(self, frame: Frame) -> dict[str, Any] | None:
        """Scan one frame now, in the calling thread, journal the result and return the
        journaled record (the refinement it asks for is run at once). For offline use and
        tests; the running service uses the threads."""
        with self._take_lock:
            job = self._take(Captured(frame, time.time(), time.monotonic()))
        outcome = self._scan_job(job)
        with self._done_cond:
            self._next_out = max(self._next_out, job.ticket + 1)
        record = self._finish(outcome)
        pending = self._pop_refine()
        if pending is not None:
            self._run_refine(*pending)
        return record

    def _finish(self, outcome: _Outcome) -> dict[str, Any] | None:
        """Track update, journal and counters for one finished scan (in frame order)."""
        job = outcome.job
        frame = job.captured.frame
        if outcome.scan is None:
            self.state.scan_errors += 1
            self.state.last_error = outcome.error
            return None
        live = outcome.scan
        result = live.result
        self._adopt_track(live)
        now = time.monotonic()
        state = self.state
        state.frames_scanned += 1
        state.paths[result.path] = state.paths.get(result.path, 0) + 1
        state.last_scan_ms = result.timings_ms.get("total")
        state.last_lag_s = now - job.captured.mono_s
        self._keep_previews(frame, result)
        record = self._record(job, result, now)
        record["latency_ms"] = round((time.monotonic() - job.captured.mono_s) * 1e3, 2)
        try:
            Result.model_validate(record)
        except ValidationError as exc:  # a field nobody declared: journaled all the same
            state.schema_errors += 1
            log.error("result of frame %s does not match the declared record: %s", frame.sequence, exc)
        try:
            stored = self.journal.append(record)
        except JournalError as exc:
            state.journal_errors += 1
            state.last_error = str(exc)
            log.error("result of frame %s not journaled: %s", frame.sequence, exc)
            stored = {"id": None, **record}  # still broadcast: never dropped silently
        state.last_result_s = now
        state.last_latency_ms = record["latency_ms"]
        for code in result.codes:
            shown = code.text if self.log_payloads else f"hmac:{payload_hash(code.text)}"
            log.info(
                "decoded %s (result %s, frame %s, %.0f mm, %s)",
                shown,
                stored["id"],
                frame.sequence,
                result.distance_mm,
                result.path,
            )
        if live.refine is not None and live.track is not None:
            self._submit_refine(live.refine, live.track, frame.sequence)
        return stored

    def _adopt_track(self, live: LiveScan) -> None:
        with self._lock:
            track = self._track = next_track(self._track, live)
            tracked = live.result.path == "tracked" and track is not None
            if track is not None and tracked:
                self._tracked_on = track.distance_sequence
        if tracked:
            with self._refine_cond:  # the still scene's refinement is due now
                self._refine_cond.notify_all()

    # -- refinement ------------------------------------------------------------------------
    def _submit_refine(self, job: Callable[[], Refined], track: Track, sequence: int) -> None:
        with self._refine_cond:
            self._refine_job = (job, track, sequence)  # only the newest waits
            self._refine_cond.notify_all()

    def _pop_refine(self) -> tuple[Callable[[], Refined], Track, int | None] | None:
        with self._refine_cond:
            pending, self._refine_job = self._refine_job, None
            return pending

    def _refine_loop(self) -> None:
        set_thread_fft_workers(1 if self.scan_workers > 1 else None)
        lower_thread_priority(REFINE_NICE)
        while not self._stop.is_set():
            with self._refine_cond:
                pending = self._refine_job
                if pending is not None and self._superseded(pending[1]):
                    self._refine_job = None  # dropped below, unrun
                elif pending is None or not self._refine_due(pending[1]):
                    self._refine_cond.wait(0.2)  # woken by a new job or a tracked frame
                    continue
                else:
                    self._refine_job = None
            self._run_refine(*pending)

    def _superseded(self, track: Track) -> bool:
        """Whether a newer measurement (the code moved, or left) replaced ``track``'s: its job's
        outcome would be discarded (pipeline.live.refined_track), except the per-code
        distances of several codes, which a newer measurement of the same still scene takes."""
        with self._lock:
            current = self._track
        if len(track.texts) > 1:
            return False
        return current is None or current.distance_sequence != track.distance_sequence

    def _refine_due(self, track: Track) -> bool:
        """Whether ``track``'s job should run now: once a later frame re-read the code where it
        was measured (the scene is still; while it moves, each frame is measured afresh and
        the fit of any one of them would be stale before it lands). Several codes' own
        distances are due at once: their results wait for them to be placed in the zone."""
        if len(track.texts) > 1:
            return True
        with self._lock:
            return self._tracked_on == track.distance_sequence

    def _run_refine(self, job: Callable[[], Refined], track: Track, sequence: int | None) -> None:
        if self._superseded(track):
            self.state.refinements_dropped += 1
            return
        try:
            refined = job()
        except Exception:
            log.exception("distance refinement of frame %s failed", sequence)
            return
        with self._lock:
            if refined.refinement is not None:
                self.state.refinements += 1
            self._track = refined_track(self._track, track, refined, sequence)

    # -- records ---------------------------------------------------------------------------
    def _record(self, job: _Job, result: ScanResult, now: float) -> dict[str, Any]:
        frame = job.captured.frame
        body = result.to_dict(include_curve=True)
        codes = []
        zone = self.zone_mm
        # several codes whose own distances are still being measured (the refinement job of a
        # live measurement, pipeline.live): the frame's distance is none of theirs, so none is
        # placed in the zone until its own distance arrives in a later result
        pending = len(body["codes"]) > 1 and job.options.per_code_depth and job.options.refine_distance
        for code in body["codes"]:
            # a code's own distance where the frame was measured per code, else the frame's
            own = code.get("distance_mm")
            distance = result.distance_mm if own is None else own
            in_zone = zone is None or (not (pending and own is None) and zone[0] <= distance <= zone[1])
            code["in_zone"] = in_zone
            # a code outside the zone is not a sighting: it must not make the same code,
            # brought into the zone a moment later, a repeat
            code["new"] = self.repeats.check(code["text"], now) if in_zone else False
            codes.append(code)
        body["codes"] = codes
        body["frame"] = {
            "sequence": frame.sequence,
            "camera_id": frame.camera_id,
            "pixel_format": frame.pixel_format,
            "exposure_us": frame.exposure_us,
            "gain_db": frame.gain_db,
            "captured_s": job.captured.wall_s,
        }
        track = job.track
        body["live"] = {
            "path": result.path,
            "focus_hint_mm": None if track is None else track.focus_distance_mm,
            "warm_start": result.quality.warm_start,
        }
        if job.stack is not None:
            body["live"].update(job.stack.to_dict())
        if frame.truth is not None:
            body["truth"] = dict(frame.truth)
        body.pop("sequence", None)
        return body

    def _keep_previews(self, frame: Frame, result: ScanResult) -> None:
        images = {"raw": frame.pixels}  # read-only; converted only when a preview is asked for
        if result.backprop is not None:
            images["bp"] = result.backprop
        if result.reconstruction is not None:
            images["recon"] = result.reconstruction
        self.latest_images = images
        self.latest_focus = result.focus.to_dict()
