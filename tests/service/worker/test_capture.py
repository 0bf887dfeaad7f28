"""The capture loop: frames stamped into the mailbox, faults counted, and the frame hooks'
seam (each raw frame and the driver, on the capture thread, errors contained)."""

from __future__ import annotations

import threading

import numpy as np

from fzascan.drivers.base import Driver, Frame
from fzascan.service.worker import Capture, Mailbox, WorkerState

from .conftest import ListDriver, frame


def capture(driver: ListDriver, hooks=(), lossless: bool = False) -> tuple[Capture, Mailbox, WorkerState]:
    box, state = Mailbox(), WorkerState()
    cap = Capture(
        driver=driver, mailbox=box, state=state, read_timeout_s=0.05, lossless=lossless, hooks=hooks
    )  # type: ignore[arg-type]
    return cap, box, state


def test_frames_are_stamped_into_the_mailbox_and_a_replaced_one_is_counted():
    cap, box, state = capture(ListDriver([frame(0), frame(1)]))
    cap.run(threading.Event())  # returns at the end of the stream
    assert state.state == "ended" and state.last_error == "no more frames"
    assert (state.frames_captured, state.frames_dropped) == (2, 1)
    newest = box.get(0.0)
    assert newest is not None and newest.frame.sequence == 1 and state.last_frame_s == newest.mono_s


def test_hooks_see_every_raw_frame_and_the_driver_before_the_mailbox():
    seen: list[tuple[int, bool, bool]] = []
    box_ref: list[Mailbox] = []

    def hook(raw: Frame, driver: Driver) -> None:
        # the raw frame as delivered, before binning, and before it is in the mailbox
        seen.append((raw.sequence, raw.pixels.shape == (512, 512), box_ref[0].wait_empty(0.0)))
        driver.set_control("exposure_us", 100.0 * (raw.sequence + 1))  # type: ignore[attr-defined]

    driver = ListDriver([frame(0), frame(1), frame(2)])
    cap, box, state = capture(driver, hooks=[hook])
    box_ref.append(box)
    for _ in range(3):
        cap.deliver(driver.read(0.0))
        box.get(0.0)
    assert seen == [(0, True, True), (1, True, True), (2, True, True)]
    assert driver.controls == [("exposure_us", 100.0), ("exposure_us", 200.0), ("exposure_us", 300.0)]
    assert state.hook_errors == 0 and state.frames_captured == 3


def test_a_hook_that_raises_is_counted_and_shown_and_never_reaches_the_capture_loop():
    calls: list[int] = []

    def broken(raw: Frame, driver: Driver) -> None:
        raise RuntimeError("exposure out of range")

    def after(raw: Frame, driver: Driver) -> None:
        calls.append(raw.sequence)

    cap, _, state = capture(ListDriver([frame(0), frame(1)]), hooks=[broken, after])
    cap.run(threading.Event())
    assert state.hook_errors == 2 and calls == [0, 1]  # the other hooks still ran
    assert state.frames_captured == 2 and state.state == "ended"  # the frames went on
    cap.deliver(frame(2))
    assert state.last_error == "frame hook failed: RuntimeError: exposure out of range"


def test_driver_faults_are_counted_and_capture_goes_on():
    class Flaky(ListDriver):
        def __init__(self) -> None:
            super().__init__([frame(0)])
            self.reads = 0

        def read(self, timeout_s: float) -> Frame:
            self.reads += 1
            if self.reads == 1:
                raise ValueError("driver bug")
            return super().read(timeout_s)

    cap, _, state = capture(Flaky())
    cap.run(threading.Event())
    assert state.frames_captured == 1 and state.state == "ended"


def test_lossless_capture_waits_until_the_frame_is_taken():
    driver = ListDriver([frame(i, np.zeros((4, 4), np.float32)) for i in range(3)])
    cap, box, state = capture(driver, lossless=True)
    stop = threading.Event()
    runner = threading.Thread(target=cap.run, args=(stop,))
    runner.start()
    taken = []
    try:
        for _ in range(300):  # bounded: each get waits at most a second
            item = box.get(1.0)
            if item is not None:
                taken.append(item.frame.sequence)
            if len(taken) == 3:
                break
    finally:
        stop.set()
        runner.join(30.0)
    assert taken == [0, 1, 2] and state.frames_dropped == 0


def test_what_a_hook_returns_travels_with_the_frame():
    def light(raw: Frame, driver: Driver) -> object:
        return ("light", raw.sequence)

    def quiet(raw: Frame, driver: Driver) -> None:
        return None

    driver = ListDriver([frame(0), frame(1)])
    cap, box, _ = capture(driver, hooks=[quiet, light, quiet])
    notes = []
    for _ in range(2):
        cap.deliver(driver.read(0.0))
        got = box.get(0.0)
        assert got is not None
        notes.append(got.notes)
    assert notes == [(("light", 0),), (("light", 1),)]
