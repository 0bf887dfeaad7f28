"""The background worker: capture thread -> one-slot mailbox -> scan threads -> publisher.

The worker is composed of parts, each a module of this package with one job:

:mod:`.capture`
    ``fzascan-capture``: the driver's frames, stamped at delivery, through the frame hooks
    (:class:`FrameHook`: the seam for per-frame control on the capture thread, such as
    exposure) into the one-slot :class:`Mailbox` (newest wins, or lossless).
:mod:`.intake`
    Taking a frame, in frame order: binning, accumulation, the track snapshot (:class:`Intake`).
:mod:`.outbox`
    Tickets in frame order in, outcomes out in ticket order (:class:`Outbox`), so results
    leave in frame order and the journal's ids stay monotonic.
:mod:`.scanning`
    One taken frame through :func:`pipeline.live.scan_live` to its :class:`Outcome`.
:mod:`.record`
    The published record, a pure function of the scan and its frame.
:mod:`.refine`
    The refine scheduler: the newest shadow-fit job, due once the scene is still, dropped
    when a newer measurement replaced it (:class:`RefineScheduler`).
:mod:`.track`
    The stream's track, shared by the intake, the publisher and the refine thread.
:mod:`.warmup`
    A simulated frame scanned in every scan thread before the driver starts.
:mod:`.state`
    :class:`WorkerOptions` (the worker's fixed settings) and :class:`WorkerState` (the
    counters ``/health`` shows, each written under its lock).
:mod:`.core`
    :class:`Worker`, which composes them into threads; ``process()`` takes the same path.

With a zone (``zone_mm``), each code is in or out of it by its own distance where it has one,
else by the frame's; the codes of a frame of several whose own distances have not arrived yet
are reported ``in_zone: false`` (not ``new``) until they do. Logs name payloads by hash unless
``log_payloads`` is set.
"""

from .capture import Capture, Captured, FrameHook, Mailbox
from .core import GIL_SWITCH_S, Worker
from .intake import Binned, Intake, Taken, bin_for_scan, binning_factor
from .outbox import Outbox
from .record import build_record, codes_in_zone
from .refine import REFINE_NICE, RefineJob, RefineScheduler, due, lower_thread_priority, superseded
from .scanning import Outcome, scan_taken
from .state import WorkerOptions, WorkerState
from .track import TrackState
from .warmup import WarmFrame, warm_up_frame, warm_up_kernels, warm_up_thread

__all__ = [
    "GIL_SWITCH_S",
    "REFINE_NICE",
    "Binned",
    "Capture",
    "Captured",
    "FrameHook",
    "Intake",
    "Mailbox",
    "Outbox",
    "Outcome",
    "RefineJob",
    "RefineScheduler",
    "Taken",
    "TrackState",
    "WarmFrame",
    "Worker",
    "WorkerOptions",
    "WorkerState",
    "bin_for_scan",
    "binning_factor",
    "build_record",
    "codes_in_zone",
    "due",
    "lower_thread_priority",
    "scan_taken",
    "superseded",
    "warm_up_frame",
    "warm_up_kernels",
    "warm_up_thread",
]
