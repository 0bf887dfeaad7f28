"""The worker: the parts of this package composed into the service's threads.

``fzascan-capture`` warms up (:mod:`.warmup`), starts the driver and runs the capture loop
(:class:`.capture.Capture`: driver -> frame hooks -> mailbox). Each ``fzascan-scan-<i>`` takes
a frame in order (mailbox -> ticket from the :class:`.outbox.Outbox` -> :class:`.intake.Intake`),
scans it (:func:`.scanning.scan_taken`) and releases its ticket with the outcome.
``fzascan-publish`` takes outcomes in ticket order and publishes each (:meth:`Worker._publish`:
the track adopted, the record built by :mod:`.record`, journaled with the others of its
wake-up in one transaction, broadcast after the commit).
``fzascan-refine`` runs what the :class:`.refine.RefineScheduler` says is due. ``process()``
takes the same path in the calling thread, one frame at a time.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
from pydantic import ValidationError

from fzascan.drivers.base import Driver, Frame
from fzascan.pipeline.accumulate import FrameAccumulator
from fzascan.pipeline.live import LiveOptions
from fzascan.pipeline.operators import set_thread_fft_workers
from fzascan.pipeline.optics import CameraModel
from fzascan.pipeline.scan import ScanOptions, ScanResult

from ..results import Journal, JournalError, RepeatTracker, payload_hash
from ..schema import Result
from .capture import Capture, Captured, FrameHook, Mailbox
from .intake import Intake, Taken
from .outbox import Outbox
from .record import build_record, codes_in_zone
from .refine import REFINE_NICE, RefineJob, RefineScheduler, lower_thread_priority
from .scanning import Outcome, scan_taken
from .state import WorkerOptions, WorkerState
from .track import TrackState
from .tuning import ProcessTuning
from .warmup import WarmFrame, warm_up_frame, warm_up_kernels, warm_up_thread

log = logging.getLogger("fzascan.worker")

#: Most outcomes the publisher journals in one transaction (one wake-up's).
PUBLISH_GROUP = 64

#: The interpreter's switch interval while a worker runs (seconds; Python's default is 5 ms).
GIL_SWITCH_S = 0.001


class Worker:
    """Frames from ``driver`` scanned and published in frame order (see the module docstring).

    ``scan_options`` and ``live_options``: how frames are scanned (``update_options`` changes
    the scan options while running); ``worker_options``: how the worker runs; ``journal`` and
    ``publish``: where each record goes (journaled first, then given to ``publish``);
    ``repeats``: the repeat tracker (for example one restored from the journal, so a restart
    does not mark a payload seen moments ago as new), a fresh one by default; ``frame_hooks``:
    called on the capture thread with each raw frame and the driver (:class:`.capture.FrameHook`)."""

    def __init__(
        self,
        *,
        driver: Driver,
        camera: CameraModel,
        scan_options: ScanOptions,
        journal: Journal,
        publish: Callable[[dict[str, Any]], None],
        worker_options: WorkerOptions | None = None,
        live_options: LiveOptions | None = None,
        repeats: RepeatTracker | None = None,
        frame_hooks: Sequence[FrameHook] = (),
    ) -> None:
        opts = worker_options or WorkerOptions()
        self.driver = driver
        self.camera = camera
        self.worker_options = opts
        self.live = live_options or LiveOptions()
        self.journal = journal
        self.publish = publish
        self.repeats = repeats if repeats is not None else RepeatTracker(opts.repeat_window_s)
        self.state = WorkerState(last_result_id=journal.last_id())
        self.mailbox = Mailbox()
        self.tracks = TrackState()
        self.intake = Intake(
            camera=camera,
            options=scan_options,
            tracks=self.tracks,
            accumulate_frames=opts.accumulate_frames,
            motion_threshold=opts.motion_threshold,
        )
        self.outbox: Outbox[Outcome] = Outbox()
        self.refiner = RefineScheduler(tracks=self.tracks, state=self.state)
        self.capture = Capture(
            driver=driver,
            mailbox=self.mailbox,
            state=self.state,
            read_timeout_s=opts.read_timeout_s,
            lossless=opts.lossless,
            hooks=frame_hooks,
        )
        self.latest_images: dict[str, np.ndarray] = {}
        self.latest_focus: dict[str, Any] | None = None
        self._stop = threading.Event()
        self._take_lock = threading.Lock()  # frame order: mailbox, ticket, intake
        self._threads_lock = threading.Lock()  # the thread lists, against a stop mid-start
        self._threads: list[threading.Thread] = []
        self._scan_threads: list[threading.Thread] = []
        #: the process-wide settings applied while the worker runs, restored by stop()
        self.tuning = ProcessTuning(switch_interval_s=GIL_SWITCH_S)

    # -- settings --------------------------------------------------------------------------
    @property
    def options(self) -> ScanOptions:
        """The scan options frames are taken with now."""
        return self.intake.options

    @property
    def accumulator(self) -> FrameAccumulator:
        """The still-scene accumulator frames are folded into now."""
        return self.intake.accumulator

    def update_options(
        self,
        options: ScanOptions,
        *,
        repeat_window_s: float,
        accumulate_frames: int | None = None,
        motion_threshold: float | None = None,
    ) -> None:
        """Apply a settings change: the next frame is scanned afresh with it."""
        self.repeats.window_s = repeat_window_s
        self.intake.configure(options, accumulate_frames, motion_threshold)

    def register_metrics(self, registry: Any) -> None:
        """``fzascan_frames_skipped_total{reason}`` in ``registry``: the frames taken but not
        scanned (the exposure loop called them unusable), read at scrape time."""
        from prometheus_client.core import CounterMetricFamily

        state = self.state

        class Skipped:
            def collect(self) -> Iterator[CounterMetricFamily]:
                family = CounterMetricFamily(
                    "fzascan_frames_skipped",
                    "Frames taken but not scanned, by reason (the exposure loop called them unusable)",
                    labels=["reason"],
                )
                with state.lock:
                    counts = dict(state.frames_skipped)
                for reason, n in sorted(counts.items()):
                    family.add_metric([reason], n)
                yield family

            def describe(self) -> list[CounterMetricFamily]:
                return []

        registry.register(Skipped())

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        """Start warming up in the background; capture starts once every scan thread is warm.

        The interpreter's switch interval is lowered to :data:`GIL_SWITCH_S` (never raised)
        until :meth:`stop` (:attr:`tuning`): the scan threads hold the GIL only between their
        compiled stages, and a thread back from an FFT waits up to one interval for the GIL
        while another runs Python code."""
        self.tuning.apply()
        self._spawn(self._startup, "fzascan-capture")

    def stop(self, timeout_s: float = 10.0) -> None:
        """Stop every thread, waiting up to ``timeout_s`` in all (a hung driver read or scan
        must not hold shutdown): what is scanned by then is still published."""
        with self._threads_lock:
            self._stop.set()
            threads = list(self._threads)
        self.mailbox.close()
        self.outbox.wake()
        self.refiner.wake()
        deadline = time.monotonic() + timeout_s
        for t in threads:
            t.join(max(0.0, deadline - time.monotonic()))
        with self.state.lock:
            self.state.state = "stopped"
        self.tuning.restore()

    def threads(self) -> list[threading.Thread]:
        """The worker's threads, in the order they were started."""
        with self._threads_lock:
            return list(self._threads)

    def threads_alive(self) -> dict[str, bool]:
        """Whether each of the worker's threads still runs (name -> alive), for health checks.
        The capture thread ends normally with a recording (``state`` is then ``ended``)."""
        return {t.name: t.is_alive() for t in self.threads()}

    def _spawn(self, target: Callable[..., None], name: str, *args: Any, scan: bool = False) -> None:
        with self._threads_lock:
            if self._stop.is_set():
                return
            t = threading.Thread(target=target, args=args, name=name, daemon=True)
            self._threads.append(t)
            if scan:
                self._scan_threads.append(t)
            t.start()

    def _scanning(self) -> bool:
        """Whether any scan thread still runs (one may hold a ticket)."""
        with self._threads_lock:
            return any(t.is_alive() for t in self._scan_threads)

    def _startup(self) -> None:
        t0 = time.monotonic()
        warm_up_kernels()  # compiled once per machine (numba's disk cache), loaded per start
        frame = warm_up_frame(self.camera, self.options) if self.worker_options.warm_up else None
        warm = [threading.Event() for _ in range(self.worker_options.scan_workers)]
        for i, event in enumerate(warm):
            self._spawn(self._scan_loop, f"fzascan-scan-{i}", frame, event, scan=True)
        self._spawn(self._publish_loop, "fzascan-publish")
        self._spawn(self._refine_loop, "fzascan-refine")
        for event in warm:
            while not event.wait(0.2):
                if self._stop.is_set():
                    return
        with self.state.lock:
            self.state.warm_up_s = round(time.monotonic() - t0, 3)
        if self._stop.is_set():
            return
        try:
            self.driver.start()
        except Exception as exc:  # the health state says why nothing arrives
            self.state.fault(f"driver start failed: {type(exc).__name__}: {exc}", "degraded")
            log.exception("driver start failed")
        else:
            with self.state.lock:
                self.state.state = "running"
        log.info("warm in %.2f s; capturing", self.state.warm_up_s)
        self.capture.run(self._stop)

    # -- one path for every frame: take, scan, release, publish ----------------------------
    def _take(self, source: Callable[[], Captured | None]) -> Taken | None:
        """The next frame from ``source`` with its ticket, taken in frame order."""
        with self._take_lock:
            captured = source()
            if captured is None:
                return None
            ticket = self.outbox.issue()
            try:
                return self.intake.take(captured, ticket)
            except Exception as exc:  # the ticket is held: it must still reach the outbox
                log.exception("taking frame %s failed", captured.frame.sequence)
                error = f"take failed: {type(exc).__name__}: {exc}"
                return Taken(ticket, captured, None, self.options, error=error)
            except BaseException:
                lost = Taken(ticket, captured, None, self.options, error="take ended abnormally")
                self.outbox.release(ticket, Outcome(lost, error=lost.error))
                raise

    def _scan(self, taken: Taken) -> None:
        """Scan ``taken`` and release its ticket with the outcome, whatever happens."""
        with self.state.lock:
            self.state.in_flight += 1
            self.state.max_in_flight = max(self.state.max_in_flight, self.state.in_flight)
        outcome = Outcome(taken, error="scan ended abnormally")
        try:
            outcome = scan_taken(taken, self.live)
        finally:
            with self.state.lock:
                self.state.in_flight -= 1
            self.outbox.release(taken.ticket, outcome)

    def _publish_next(self, timeout_s: float) -> tuple[bool, list[dict[str, Any]]]:
        """Publish the outcomes ready in frame order, waiting up to ``timeout_s`` for the
        first: whether one was, and the records published (none for a failed scan).

        One wake-up's outcomes (up to :data:`PUBLISH_GROUP`) are journaled in one transaction,
        one fsync for the group, and each is broadcast only after that commit: a client never
        sees a result the journal could still lose."""
        first = self.outbox.next(timeout_s)
        if first is None:
            return False, []
        outcomes = [first]
        while len(outcomes) < PUBLISH_GROUP and (more := self.outbox.next(0.0)) is not None:
            outcomes.append(more)
        ready: list[tuple[Outcome, dict[str, Any]]] = []
        for outcome in outcomes:
            try:
                record = self._publish(outcome)
            except Exception as exc:  # never let one record end the publisher
                self._publish_failed(outcome, exc)
                continue
            if record is not None:
                ready.append((outcome, record))
        published: list[dict[str, Any]] = []
        for (outcome, _), stored in zip(ready, self._journal_group(ready), strict=True):
            if stored is None:
                continue
            try:
                self._published(outcome, stored)
            except Exception as exc:
                self._publish_failed(outcome, exc)
                continue
            try:
                self.publish(stored)
            except Exception:
                log.exception("broadcast of result %s failed", stored.get("id"))
            published.append(stored)
        return True, published

    def _publish_failed(self, outcome: Outcome, exc: Exception) -> None:
        with self.state.lock:
            self.state.scan_errors += 1
            self.state.last_error = f"publish failed: {type(exc).__name__}: {exc}"
        log.exception("publishing frame %s failed", outcome.taken.captured.frame.sequence, exc_info=exc)

    def process(self, frame: Frame, *, notes: Sequence[object] = ()) -> dict[str, Any] | None:
        """Scan one frame now, in the calling thread, through the path the threads take
        (take, scan, outbox, publish), and return the journaled record (``None`` for a frame
        that failed or was skipped: counted); the refinement it asks for is run at once.
        ``notes``: what frame hooks said of it (an exposure loop's ``FrameLight``), as the
        capture thread would hand them on. For offline use and tests, on a worker that was
        not started."""
        captured = Captured.now(frame)
        if notes:
            captured = dataclasses.replace(captured, notes=tuple(notes))
        taken = self._take(lambda: captured)
        assert taken is not None
        self._scan(taken)
        _, records = self._publish_next(0.0)
        record = records[0] if records else None
        job = self.refiner.take_waiting()
        if job is not None:
            self.refiner.run(job)
        return record

    # -- threads ---------------------------------------------------------------------------
    def _scan_loop(self, warm_frame: WarmFrame | None, warm: threading.Event) -> None:
        # one FFT worker per scanning thread when several scan at once: set once, here
        set_thread_fft_workers(1 if self.worker_options.scan_workers > 1 else None)
        warm_up_thread(warm_frame, self.options, self.live)
        warm.set()
        while not self._stop.is_set():
            taken = self._take(lambda: self.mailbox.get(0.2))
            if taken is not None:
                self._scan(taken)

    def _publish_loop(self) -> None:
        while True:
            published, _ = self._publish_next(0.2)
            # stopping: publish what is scanned, wait for no scan that has ended
            if not published and self._stop.is_set():
                if self.outbox.outstanding() == 0 or not self._scanning():
                    return

    def _refine_loop(self) -> None:
        set_thread_fft_workers(1 if self.worker_options.scan_workers > 1 else None)
        lower_thread_priority(REFINE_NICE)
        while not self._stop.is_set():
            job = self.refiner.next_job(0.2)
            if job is not None:
                self.refiner.run(job)

    # -- publishing one outcome ------------------------------------------------------------
    def _publish(self, outcome: Outcome) -> dict[str, Any] | None:
        """Track update, counters and record of one finished scan (in frame order), to be
        journaled with its group (:meth:`_journal_group`); ``None`` for a failed scan."""
        taken = outcome.taken
        frame = taken.captured.frame
        live = outcome.scan
        if outcome.skipped is not None:  # counted, no record: the track and the stack stand
            with self.state.lock:
                skipped = self.state.frames_skipped
                skipped[outcome.skipped] = skipped.get(outcome.skipped, 0) + 1
            return None
        if live is None:
            with self.state.lock:
                self.state.scan_errors += 1
                self.state.last_error = outcome.error
            return None
        result = live.result
        if self.tracks.adopt(live):
            self.refiner.poke()  # the still scene's refinement is due now
        now = time.monotonic()
        with self.state.lock:
            self.state.frames_scanned += 1
            self.state.paths[result.path] = self.state.paths.get(result.path, 0) + 1
            self.state.last_scan_ms = result.timings_ms.get("total")
            self.state.last_lag_s = now - taken.captured.mono_s
        self._keep_previews(frame, result)
        in_zone = codes_in_zone(result, taken.options, self.worker_options.zone_mm)
        # a code outside the zone is not a sighting: it must not make the same code,
        # brought into the zone a moment later, a repeat
        new = [
            inside and self.repeats.check(c.text, now)
            for c, inside in zip(result.codes, in_zone, strict=True)
        ]
        latency_ms = round((time.monotonic() - taken.captured.mono_s) * 1e3, 2)
        return build_record(result=result, taken=taken, in_zone=in_zone, new=new, latency_ms=latency_ms)

    def _published(self, outcome: Outcome, stored: dict[str, Any]) -> None:
        """What follows the commit of one record (its counters, log lines and refinement job),
        in frame order."""
        taken = outcome.taken
        frame = taken.captured.frame
        live = outcome.scan
        assert live is not None
        result = live.result
        with self.state.lock:
            if stored["id"] is not None:
                self.state.last_result_id = stored["id"]
            self.state.last_result_s = time.monotonic()
            self.state.last_latency_ms = stored.get("latency_ms")
        for code in result.codes:
            shown = code.text if self.worker_options.log_payloads else f"hmac:{payload_hash(code.text)}"
            log.info(
                "decoded %s (result %s, frame %s, %.0f mm, %s)",
                shown,
                stored["id"],
                frame.sequence,
                result.distance_mm,
                result.path,
            )
        if live.refine is not None and live.track is not None:
            self.refiner.submit(RefineJob(live.refine, live.track, frame.sequence))

    def _journal_group(self, ready: list[tuple[Outcome, dict[str, Any]]]) -> list[dict[str, Any] | None]:
        """Validate and journal the records of ``ready`` in one transaction; the stored records
        in order (with their ids; an id of ``None`` when the journal refused one: it is still
        broadcast, never dropped silently; ``None`` for a record that could not be journaled
        at all, counted like a failed publish). A group the journal refuses is retried record
        by record, so one record's failure costs no other its id."""
        valid: list[bool] = []
        for outcome, record in ready:
            try:
                self._validate(record, outcome.taken.captured.frame.sequence)
            except Exception as exc:  # not a record at all: counted, never journaled
                self._publish_failed(outcome, exc)
                valid.append(False)
            else:
                valid.append(True)
        group = [item for item, ok in zip(ready, valid, strict=True) if ok]
        stored: Iterator[dict[str, Any] | None]
        try:
            stored = iter(self.journal.append_many([record for _, record in group]))
        except Exception:
            stored = iter([self._journal_one(outcome, record) for outcome, record in group])
        return [next(stored) if ok else None for ok in valid]

    def _validate(self, record: dict[str, Any], sequence: int) -> None:
        try:
            Result.model_validate(record)
        except ValidationError as exc:  # a field nobody declared: journaled all the same
            with self.state.lock:
                self.state.schema_errors += 1
            log.error("result of frame %s does not match the declared record: %s", sequence, exc)

    def _journal_one(self, outcome: Outcome, record: dict[str, Any]) -> dict[str, Any] | None:
        sequence = outcome.taken.captured.frame.sequence
        try:
            return self.journal.append(record)
        except JournalError as exc:
            with self.state.lock:
                self.state.journal_errors += 1
                self.state.last_error = str(exc)
            log.error("result of frame %s not journaled: %s", sequence, exc)
            return {"id": None, **record}
        except Exception as exc:
            self._publish_failed(outcome, exc)
            return None

    def _keep_previews(self, frame: Frame, result: ScanResult) -> None:
        images = {"raw": frame.pixels}  # read-only; converted only when a preview is asked for
        if result.backprop is not None:
            images["bp"] = result.backprop
        if result.reconstruction is not None:
            images["recon"] = result.reconstruction
        self.latest_images = images
        self.latest_focus = result.focus.to_dict()
