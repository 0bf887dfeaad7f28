"""The worker's settings and its health counters.

:class:`WorkerOptions` is what the service's settings fix for a worker's life (the scan and
live options, which ``PUT /config`` may change, are passed beside it). :class:`WorkerState`
is what ``/health`` reads: every thread writes its counters under :attr:`WorkerState.lock`,
so a counter two threads write (``scan_errors``, ``last_error``) never loses an update.
"""

from __future__ import annotations

import dataclasses
import threading
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from fzascan.service.settings import Settings


@dataclasses.dataclass(frozen=True)
class WorkerOptions:
    """How a worker runs, fixed while it runs.

    ``scan_workers``: frames scanned at once (one per core). ``read_timeout_s``: how long one
    driver read may wait. ``lossless``: capture waits until the previous frame has been taken
    for scanning, so no frame is ever replaced (a replay of a recording for offline analysis
    or tests; a live camera would fall behind the scene, so it keeps only the newest frame).
    ``accumulate_frames`` and ``motion_threshold``: the still-scene accumulator's start values
    (``PUT /config`` may change them). ``repeat_window_s``: a payload seen again within it is
    not new (the start value of the repeat tracker the worker makes when given none).
    ``zone_mm``: the (min, max) distance of codes the kiosk acts on; a code outside it is
    published with ``in_zone: false`` and never counted as seen, so it is never ``new``.
    ``log_payloads``: log decoded texts in clear instead of by hash. ``warm_up``: scan a
    simulated frame in every scan thread before the driver starts."""

    scan_workers: int = 2
    read_timeout_s: float = 2.0
    lossless: bool = False
    accumulate_frames: int = 1
    motion_threshold: float = 1.5
    repeat_window_s: float = 10.0
    zone_mm: tuple[float, float] | None = None
    log_payloads: bool = False
    warm_up: bool = True

    def __post_init__(self) -> None:
        if self.scan_workers < 1:
            raise ValueError(f"scan_workers must be >= 1, got {self.scan_workers}")

    @classmethod
    def from_settings(cls, settings: Settings) -> WorkerOptions:
        """The service settings' worker options (lossless only for a replay that asks for it)."""
        return cls(
            scan_workers=settings.scan_workers,
            read_timeout_s=settings.read_timeout_s,
            lossless=settings.driver == "replay" and settings.replay_lossless,
            accumulate_frames=settings.accumulate_frames,
            motion_threshold=settings.motion_threshold,
            repeat_window_s=settings.repeat_window_s,
            zone_mm=settings.zone_mm,
            log_payloads=settings.log_payloads,
        )


@dataclasses.dataclass
class WorkerState:
    """The counters ``/health`` shows. Writers hold :attr:`lock`; readers take single fields
    (each read is atomic) or hold it for a consistent set."""

    state: str = "starting"  # starting | running | degraded | ended | stopped
    frames_captured: int = 0
    frames_dropped: int = 0
    frames_scanned: int = 0
    scan_errors: int = 0
    journal_errors: int = 0
    hook_errors: int = 0  # frame hooks on the capture thread that raised (capture.FrameHook)
    last_error: str | None = None
    last_frame_s: float | None = None
    last_result_s: float | None = None
    last_result_id: int = 0  # the id the publisher last journaled (the journal's at start)
    last_lag_s: float | None = None
    last_scan_ms: float | None = None
    last_latency_ms: float | None = None
    warm_up_s: float | None = None
    refinements: int = 0
    refinements_dropped: int = 0  # jobs whose measurement was replaced before they started
    paths: dict[str, int] = dataclasses.field(default_factory=dict)
    #: frames taken but not scanned, by reason (the exposure loop's FrameLight.unusable)
    frames_skipped: dict[str, int] = dataclasses.field(default_factory=dict)
    schema_errors: int = 0  # records that did not validate against service.schema.Result
    in_flight: int = 0  # frames being scanned now
    max_in_flight: int = 0
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock, repr=False, compare=False)

    def fault(self, error: str, state: str | None = None) -> None:
        """Record an error as ``last_error`` and, when given, the new ``state``, at once."""
        with self.lock:
            self.last_error = error
            if state is not None:
                self.state = state
