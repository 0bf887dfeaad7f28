"""Small real objects for the worker's unit tests: a blank scan (no code: the cheapest real
``ScanResult``), frames, a driver that plays a list."""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
from collections.abc import Callable

import numpy as np

from fzascan.drivers.base import DriverStats, EndOfStream, Frame, FrameTimeout
from fzascan.pipeline.decode import Code
from fzascan.pipeline.live import LiveOptions, Track, scan_live
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, ScanResult

CAM = PRESETS["paper-sim"]
OPTIONS = ScanOptions(keep_images=False, confirm=False, binning=1)


def noise(seed: int, shape: tuple[int, int] = CAM.shape, level: float = 1000.0) -> np.ndarray:
    """A frame with no code: flat light and sensor noise."""
    rng = np.random.default_rng(seed)
    return (level + rng.normal(0.0, 5.0, shape)).astype(np.float32)


def frame(seq: int, pixels: np.ndarray | None = None, **kw: object) -> Frame:
    return Frame(noise(seq) if pixels is None else pixels, seq, float(seq), "unit", "Mono16", **kw)  # type: ignore[arg-type]


@functools.lru_cache(maxsize=1)
def blank_result() -> ScanResult:
    """A real scan of a frame with no code (the blank path ends after the transform)."""
    result = scan_live(noise(0), CAM, OPTIONS, live=LiveOptions(), track=None, moved=True).result
    assert result.path == "blank"
    return result


def result_with(*texts: str, distance_mm: float = 200.0, path: str = "bp") -> ScanResult:
    """The blank scan as if it had read ``texts`` at ``distance_mm`` on ``path``."""
    codes = [Code(t, "zxing") for t in texts]
    return dataclasses.replace(blank_result(), codes=codes, distance_mm=distance_mm, path=path)  # type: ignore[arg-type]


def track(*texts: str, sequence: int = 3, distance_mm: float = 200.0) -> Track:
    return Track(
        texts=frozenset(texts),
        distance_mm=distance_mm,
        distance_source="focus",
        distance_sequence=sequence,
        focus_distance_mm=distance_mm,
    )


def wait_for(cond: Callable[[], object], timeout_s: float = 60.0) -> None:
    """Poll ``cond`` until it holds (bounded)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.01)


class ListDriver:
    """Frames from a list, then the end of the stream (or timeouts, with ``end=False``)."""

    camera_id = "unit"

    def __init__(self, frames: list[Frame], end: bool = True) -> None:
        self.frames = list(frames)
        self.end = end
        self.stats = DriverStats()
        self.started = threading.Event()
        self.controls: list[tuple[str, float]] = []

    def open(self) -> None: ...
    def close(self) -> None: ...
    def stop(self) -> None: ...

    def start(self) -> None:
        self.started.set()

    def set_control(self, name: str, value: float) -> None:
        self.controls.append((name, value))

    def read(self, timeout_s: float) -> Frame:
        if self.frames:
            return self.frames.pop(0)
        if self.end:
            raise EndOfStream("no more frames")
        time.sleep(min(timeout_s, 0.01))
        raise FrameTimeout("no frame")
