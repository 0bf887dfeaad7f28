"""The background worker: capture thread -> one-slot mailbox -> processing thread.

The capture thread reads the driver and puts each frame in a one-slot mailbox; a newer frame
replaces one not yet processed (counted as dropped, never silently). The processing thread
scans the latest frame, starting the focus search near the distance the previous frame
found and warm-starting the reconstruction from its image when the distance barely moved
(both said in the result), then journals the result and broadcasts it.

Driver faults (timeouts, corrupt frames, a vanished camera) are counted and shown in the
health state; acquisition goes on after recovery. Logs name payloads by hash unless
``log_payloads`` is set.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.base import CorruptFrame, DeviceGone, Driver, DriverError, Frame, FrameTimeout
from pipeline import kernels
from pipeline.accumulate import FrameAccumulator
from pipeline.optics import CameraModel
from pipeline.scan import InvalidFrameError, ScanOptions, ScanResult, scan

from .results import Journal, JournalError, RepeatTracker, payload_hash

log = logging.getLogger("fzascan.worker")


class Mailbox:
    """One slot; ``put`` replaces what is there and says whether it did."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Frame | None = None
        self._closed = False

    def put(self, item: Frame) -> bool:
        with self._cond:
            replaced = self._item is not None
            self._item = item
            self._cond.notify_all()
            return replaced

    def get(self, timeout_s: float) -> Frame | None:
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
    ) -> None:
        """``lossless``: capture waits until the previous frame has been taken for scanning, so
        no frame is ever replaced (a replay of a recording for offline analysis or tests; a
        live camera would fall behind the scene, so it keeps only the newest frame).
        ``repeats``: the repeat tracker (for example one restored from the journal, so a
        restart does not mark a payload seen moments ago as new); a fresh one by default."""
        self.driver = driver
        self.lossless = lossless
        self.camera = camera
        self.options = options
        self.journal = journal
        self.publish = publish
        self.repeats = repeats if repeats is not None else RepeatTracker(repeat_window_s)
        self.log_payloads = log_payloads
        self.read_timeout_s = read_timeout_s
        self.state = WorkerState()
        self.mailbox = Mailbox()
        self.accumulator = FrameAccumulator(accumulate_frames, motion_threshold)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_distance: float | None = None
        self._last_recon: np.ndarray | None = None
        self.latest_images: dict[str, np.ndarray] = {}
        self.latest_focus: dict[str, Any] | None = None
        self._lock = threading.Lock()

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> None:
        self.driver.start()
        self.state.state = "running"
        for target, name in ((self._capture, "fzascan-capture"), (self._process, "fzascan-scan")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def threads_alive(self) -> dict[str, bool]:
        """Whether each of the worker's threads still runs (name -> alive), for health checks."""
        return {t.name: t.is_alive() for t in self._threads}

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self.mailbox.close()
        for t in self._threads:
            t.join(timeout_s)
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

    # -- capture ---------------------------------------------------------------------------
    def _capture(self) -> None:
        from drivers.replay import EndOfRecording

        while not self._stop.is_set():
            if self.lossless and not self.mailbox.wait_empty(0.2):
                continue
            try:
                frame = self.driver.read(self.read_timeout_s)
            except EndOfRecording as exc:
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
            self.state.state = "running"
            self.state.frames_captured += 1
            self.state.last_frame_s = time.monotonic()
            if self.mailbox.put(frame):
                self.state.frames_dropped += 1

    # -- processing ------------------------------------------------------------------------
    def _process(self) -> None:
        kernels.warm_up()  # compiled once per machine (numba's disk cache), loaded per start
        while not self._stop.is_set():
            frame = self.mailbox.get(0.2)
            if frame is None:
                continue
            try:
                record = self.process(frame)
            except Exception as exc:  # keep serving; the fault is in /health
                self.state.scan_errors += 1
                self.state.last_error = f"scan failed: {type(exc).__name__}: {exc}"
                log.exception("scan failed for frame %s", frame.sequence)
                continue
            if record is not None:
                self.publish(record)

    def process(self, frame: Frame) -> dict[str, Any] | None:
        """Scan one frame, journal the result and return the journaled record."""
        with self._lock:
            options = self.options
            accumulator = self.accumulator
        hint = self._last_distance
        try:
            # the running mean of a still scene (the frame itself when accumulation is off
            # or the scene moved); a frame that is not an image is refused by scan below
            stack = accumulator.add(frame.pixels) if frame.pixels.ndim == 2 else None
            result = scan(
                frame.pixels if stack is None else stack.frame,
                self.camera,
                options,
                sequence=frame.sequence,
                hint_mm=hint,
                x0=self._last_recon,
                x0_distance_mm=hint,
            )
        except InvalidFrameError as exc:
            self.state.scan_errors += 1
            self.state.last_error = f"frame {frame.sequence}: {exc}"
            return None
        now = time.monotonic()
        self.state.frames_scanned += 1
        self.state.last_scan_ms = result.timings_ms.get("total")
        self.state.last_lag_s = now - frame.timestamp_s
        if result.focus.noise_explained:
            # noise alone could have made this focus: do not steer the next frame with it
            self._last_distance, self._last_recon = None, None
        else:
            self._last_distance = result.distance_mm
            # back in sensor orientation (a view; ADMM makes it contiguous when it warm-starts)
            self._last_recon = None if result.reconstruction is None else np.rot90(result.reconstruction, 2)
        self._keep_previews(frame, result)
        record = self._record(frame, result, hint, now)
        if stack is not None:
            record["live"].update(stack.to_dict())
        try:
            stored = self.journal.append(record)
        except JournalError as exc:
            self.state.journal_errors += 1
            self.state.last_error = str(exc)
            log.error("result of frame %s not journaled: %s", frame.sequence, exc)
            stored = {"id": None, **record}  # still broadcast: never dropped silently
        self.state.last_result_s = now
        for code in result.codes:
            shown = code.text if self.log_payloads else f"sha256:{payload_hash(code.text)}"
            log.info(
                "decoded %s (result %s, frame %s, %.0f mm)",
                shown,
                stored["id"],
                frame.sequence,
                result.distance_mm,
            )
        return stored

    def _record(self, frame: Frame, result: ScanResult, hint: float | None, now: float) -> dict[str, Any]:
        body = result.to_dict(include_curve=True)
        codes = []
        for code in body["codes"]:
            code["new"] = self.repeats.check(code["text"], now)
            codes.append(code)
        body["codes"] = codes
        body["frame"] = {
            "sequence": frame.sequence,
            "camera_id": frame.camera_id,
            "pixel_format": frame.pixel_format,
            "exposure_us": frame.exposure_us,
            "gain_db": frame.gain_db,
        }
        body["live"] = {"focus_hint_mm": hint, "warm_start": result.quality.get("warm_start", False)}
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
