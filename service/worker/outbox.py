"""The ordered outbox: frames are scanned in parallel, their results leave in frame order.

Each frame gets a ticket when it is taken (:meth:`Outbox.issue`, in frame order); the thread
that scanned it hands its outcome in under that ticket (:meth:`Outbox.release`), whenever it
finishes; :meth:`Outbox.next` gives outcomes in ticket order, so results leave in frame order
and the journal's ids stay monotonic. Every issued ticket must be released exactly once, with
an outcome even when the scan failed: a ticket never released would hold back every later
frame.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class Outbox(Generic[T]):
    """Tickets in frame order in, outcomes out in ticket order."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._issued = 0
        self._next_out = 0
        self._done: dict[int, T] = {}

    def issue(self) -> int:
        """The next frame's ticket (the caller serialises taking, so tickets follow frames)."""
        with self._cond:
            ticket = self._issued
            self._issued += 1
            return ticket

    def release(self, ticket: int, outcome: T) -> None:
        """Hand in the outcome of ``ticket``'s frame (a failed scan's too)."""
        with self._cond:
            if not self._next_out <= ticket < self._issued or ticket in self._done:
                raise ValueError(f"ticket {ticket} was not issued or is already released")
            self._done[ticket] = outcome
            self._cond.notify_all()

    def next(self, timeout_s: float) -> T | None:
        """The next outcome in ticket order, waiting up to ``timeout_s`` for it; ``None`` when
        it has not been released by then, or when :meth:`wake` cut the wait short."""
        with self._cond:
            if self._next_out not in self._done:
                self._cond.wait(timeout_s)
            if self._next_out not in self._done:
                return None
            self._next_out += 1
            return self._done.pop(self._next_out - 1)

    def outstanding(self) -> int:
        """Tickets issued whose outcome has not been given out yet."""
        with self._cond:
            return self._issued - self._next_out

    def wake(self) -> None:
        """End the wait of a thread in :meth:`next` now (it returns what is ready, or ``None``)."""
        with self._cond:
            self._cond.notify_all()
