"""The capture side: the driver's frames, stamped, into a one-slot mailbox.

:class:`Capture` runs on the ``fzascan-capture`` thread. It reads the driver and puts each
frame, stamped with the wall and monotonic clocks at delivery, in a :class:`Mailbox`; a newer
frame replaces one not yet taken (counted as dropped, never silently). In lossless mode it
waits for the slot to empty instead. Driver faults are counted and shown in the health state;
acquisition goes on after recovery.

**Frame hooks** (:class:`FrameHook`) are the seam for work that must see every raw frame as
the camera delivered it and may act on the driver, such as an exposure control loop: each
hook is called on the capture thread with the raw :class:`~fzascan.drivers.base.Frame`
(before binning, accumulation or scanning, and before the mailbox, so a frame the mailbox
later drops was still observed) and the driver. Register hooks when building the worker
(``Worker(..., frame_hooks=[hook])``). A hook runs in the capture loop, so it must be quick;
an exception it raises never reaches the loop: it is logged, counted
(``WorkerState.hook_errors``) and shown as the health state's ``last_error``. What a hook
returns, other than ``None``, travels with the frame (``Captured.notes``, in hook order):
the exposure loop's :class:`~fzascan.service.exposure.FrameLight`, which the intake reads.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Sequence
from typing import Protocol

from fzascan.drivers.base import (
    CorruptFrame,
    DeviceGone,
    Driver,
    DriverError,
    EndOfStream,
    Frame,
    FrameTimeout,
)

from .state import WorkerState

log = logging.getLogger("fzascan.worker")


@dataclasses.dataclass(frozen=True)
class Captured:
    """A frame as the capture thread received it: wall-clock (``time.time()``) and monotonic
    times of delivery, so latency is measured from the moment the driver handed it over, and
    what the frame hooks said of it (``notes``: their return values other than ``None``)."""

    frame: Frame
    wall_s: float
    mono_s: float
    notes: tuple[object, ...] = ()

    @classmethod
    def now(cls, frame: Frame) -> Captured:
        """``frame`` stamped with the clocks as they read now."""
        return cls(frame, time.time(), time.monotonic())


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


class FrameHook(Protocol):
    """Called on the capture thread with each raw frame and the driver that delivered it (see
    the module docstring); what it returns other than ``None`` travels with the frame
    (``Captured.notes``) and its exceptions are contained."""

    def __call__(self, frame: Frame, driver: Driver) -> object | None: ...


class Capture:
    """The capture loop: driver -> frame hooks -> mailbox, with its counters in ``state``."""

    def __init__(
        self,
        *,
        driver: Driver,
        mailbox: Mailbox,
        state: WorkerState,
        read_timeout_s: float,
        lossless: bool = False,
        hooks: Sequence[FrameHook] = (),
    ) -> None:
        self.driver = driver
        self.mailbox = mailbox
        self.state = state
        self.read_timeout_s = read_timeout_s
        self.lossless = lossless
        self.hooks = tuple(hooks)

    def run(self, stop: threading.Event) -> None:
        """Capture until ``stop`` is set or the driver's stream ends."""
        while not stop.is_set():
            if self.lossless and not self.mailbox.wait_empty(0.2):
                continue
            try:
                frame = self.driver.read(self.read_timeout_s)
            except EndOfStream as exc:
                self.state.fault(str(exc), "ended")
                log.info("capture ended: %s", exc)
                return
            except (FrameTimeout, CorruptFrame, DeviceGone, DriverError) as exc:
                self.state.fault(str(exc), "degraded")
                log.warning("capture fault: %s", exc)
                if isinstance(exc, DeviceGone):
                    time.sleep(0.05)  # the driver's backoff paces the retries
                continue
            except Exception as exc:  # a driver bug must not kill the service
                self.state.fault(f"{type(exc).__name__}: {exc}", "degraded")
                log.exception("unexpected capture error")
                time.sleep(0.1)
                continue
            self.deliver(frame)

    def deliver(self, frame: Frame) -> None:
        """One frame the driver delivered: stamped, shown to the hooks, put in the mailbox."""
        captured = Captured.now(frame)
        notes = self.observe(frame)
        if notes:
            captured = dataclasses.replace(captured, notes=notes)
        with self.state.lock:
            self.state.state = "running"
            self.state.frames_captured += 1
            self.state.last_frame_s = captured.mono_s
        if self.mailbox.put(captured):
            with self.state.lock:
                self.state.frames_dropped += 1

    def observe(self, frame: Frame) -> tuple[object, ...]:
        """Run every frame hook on ``frame`` and return what they said of it (their return
        values other than ``None``, in hook order); a hook that raises is logged and counted,
        and the others still run."""
        notes: list[object] = []
        for hook in self.hooks:
            try:
                note = hook(frame, self.driver)
            except Exception as exc:  # a hook must never end or stall the capture loop
                log.exception("frame hook %r failed on frame %s", hook, frame.sequence)
                with self.state.lock:
                    self.state.hook_errors += 1
                    self.state.last_error = f"frame hook failed: {type(exc).__name__}: {exc}"
                continue
            if note is not None:
                notes.append(note)
        return tuple(notes)
