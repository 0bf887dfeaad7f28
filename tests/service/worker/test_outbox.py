"""The ordered outbox: outcomes leave in ticket order whatever order the scans finish in."""

from __future__ import annotations

import threading

import pytest

from fzascan.service.worker import Outbox

from .conftest import wait_for


def test_outcomes_leave_in_ticket_order_whatever_order_they_are_released_in():
    box: Outbox[str] = Outbox()
    tickets = [box.issue() for _ in range(4)]
    assert tickets == [0, 1, 2, 3] and box.outstanding() == 4
    box.release(2, "c")
    box.release(1, "b")
    assert box.next(0.0) is None  # ticket 0 still scanning: nothing may leave before it
    box.release(0, "a")
    assert [box.next(0.0), box.next(0.0), box.next(0.0)] == ["a", "b", "c"]
    assert box.next(0.0) is None and box.outstanding() == 1
    box.release(3, "d")
    assert box.next(0.0) == "d" and box.outstanding() == 0


def test_a_failed_scans_outcome_releases_its_ticket_so_later_frames_leave():
    box: Outbox[tuple[str, str | None]] = Outbox()
    first, second = box.issue(), box.issue()
    box.release(second, ("ok", None))
    box.release(first, ("failed", "scan failed: RuntimeError"))  # a failure is an outcome too
    assert box.next(0.0) == ("failed", "scan failed: RuntimeError")
    assert box.next(0.0) == ("ok", None)


def test_a_ticket_is_released_once_and_only_when_issued():
    box: Outbox[int] = Outbox()
    with pytest.raises(ValueError):
        box.release(0, 0)  # never issued
    ticket = box.issue()
    box.release(ticket, 1)
    with pytest.raises(ValueError):
        box.release(ticket, 2)
    assert box.next(0.0) == 1
    with pytest.raises(ValueError):
        box.release(ticket, 3)  # already given out


def test_a_release_wakes_the_waiting_publisher_and_wake_ends_its_wait():
    box: Outbox[str] = Outbox()
    got: list[str | None] = []
    ticket = box.issue()
    taker = threading.Thread(target=lambda: got.append(box.next(60.0)))
    taker.start()
    box.release(ticket, "x")
    taker.join(30.0)
    assert got == ["x"]
    # with nothing released, wake() ends the wait empty-handed (a stop)
    waiter = threading.Thread(target=lambda: got.append(box.next(60.0)))
    waiter.start()

    def woken() -> bool:
        box.wake()
        return not waiter.is_alive()

    wait_for(woken)
    assert got == ["x", None]
