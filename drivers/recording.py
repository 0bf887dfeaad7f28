"""Recordings: a directory with ``manifest.json`` and one 16-bit PNG per frame.

::

    {"format": "fzascan-recording/1",
     "camera": {camera object},
     "frames": [{"file": "000000.png", "timestamp_s": 0.0,
                 "truth": {"distance_mm": 250.0, "codes": ["..."]}}]}

``truth`` is optional, so a real capture fits the same format. This is the unit the replay
driver plays and the benchmarks read. The writer keeps the manifest valid after every frame
(written to a temporary file and renamed), so an interrupted recording, or a full disk,
leaves every frame written so far readable.

:func:`write_recording` writes any sequence of frames (a simulator's, say) as a recording;
:func:`record_driver` writes what a driver delivers, skipping frames that time out or arrive
damaged for a while before giving up. ``fzascan record`` is a shell over the two.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from fzascan.pipeline.optics import CameraModel

from .base import CorruptFrame, Driver, DriverError, FrameTimeout
from .frame_files import FrameFileError, read_frame, write_frame

FORMAT = "fzascan-recording/1"
MANIFEST = "manifest.json"


class RecordingError(ValueError):
    """A recording that cannot be read or written, with the reason."""


@dataclasses.dataclass(frozen=True)
class RecordedFrame:
    file: str
    timestamp_s: float
    truth: Mapping[str, Any] | None = None


@dataclasses.dataclass(frozen=True)
class Recording:
    root: Path
    camera: CameraModel
    frames: tuple[RecordedFrame, ...]

    def read(self, index: int) -> npt.NDArray[Any]:
        """The pixel array of frame ``index`` (a :class:`FrameFileError` if it is damaged)."""
        return read_frame(self.root / self.frames[index].file)

    def __len__(self) -> int:
        return len(self.frames)


def read_recording(root: str | os.PathLike[str]) -> Recording:
    root = Path(root)
    path = root / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise RecordingError(f"{root}: no {MANIFEST}; not a recording") from None
    except (OSError, ValueError) as exc:
        raise RecordingError(f"{path}: unreadable manifest: {exc}") from None
    if not isinstance(data, Mapping) or not isinstance(data.get("frames"), list):
        raise RecordingError(f"{path}: manifest needs a 'frames' list")
    try:
        camera = CameraModel.from_dict(data.get("camera", {}))
    except ValueError as exc:
        raise RecordingError(f"{path}: invalid camera: {exc}") from None
    frames = []
    last_t = -math.inf
    for i, entry in enumerate(data["frames"]):
        if not isinstance(entry, Mapping) or not isinstance(entry.get("file"), str):
            raise RecordingError(f"{path}: frame {i} needs a 'file'")
        name = entry["file"]
        if Path(name).name != name or name.startswith("."):
            raise RecordingError(f"{path}: frame {i} file {name!r} must be a plain name inside the recording")
        t = entry.get("timestamp_s", float(i))
        if isinstance(t, bool) or not isinstance(t, (int, float)) or not math.isfinite(t) or t < last_t:
            raise RecordingError(f"{path}: frame {i} timestamp_s must be finite and non-decreasing")
        last_t = float(t)
        truth = entry.get("truth")
        if truth is not None and not isinstance(truth, Mapping):
            raise RecordingError(f"{path}: frame {i} truth must be an object")
        frames.append(RecordedFrame(name, float(t), truth))
    return Recording(root, camera, tuple(frames))


class RecordingWriter:
    """Write frames into a new (or empty) directory; use as a context manager."""

    def __init__(self, root: str | os.PathLike[str], camera: CameraModel) -> None:
        self.root = Path(root)
        self.camera = camera
        self.frames: list[dict[str, Any]] = []
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise RecordingError(f"{self.root}: cannot create: {exc.strerror or exc}") from None
        if any(self.root.iterdir()):
            raise RecordingError(f"{self.root}: not empty; refusing to mix recordings")

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def add(self, frame: npt.ArrayLike, timestamp_s: float, truth: Mapping[str, Any] | None = None) -> str:
        """Write one frame of integer ADU values and update the manifest."""
        arr = np.asarray(frame)
        if not np.all(np.isfinite(arr)) or not np.array_equal(arr, np.rint(arr)):
            raise RecordingError("recordings hold integer ADU frames (simulate with a 'quantize' effect)")
        name = f"{len(self.frames):06d}.png"
        try:
            write_frame(self.root / name, arr)
        except FrameFileError as exc:
            raise RecordingError(f"{self.root / name}: {exc}") from None
        entry: dict[str, Any] = {"file": name, "timestamp_s": float(timestamp_s)}
        if truth is not None:
            entry["truth"] = dict(truth)
        self.frames.append(entry)
        self._write_manifest()
        return name

    def _write_manifest(self) -> None:
        data = {"format": FORMAT, "camera": self.camera.to_dict(), "frames": self.frames}
        tmp = self.root / (MANIFEST + ".tmp")
        try:
            tmp.write_text(json.dumps(data, indent=1))
            os.replace(tmp, self.root / MANIFEST)
        except OSError as exc:
            raise RecordingError(f"{self.root / MANIFEST}: cannot write: {exc.strerror or exc}") from None

    def close(self) -> None:
        if not (self.root / MANIFEST).exists():
            self._write_manifest()


#: a read that keeps failing (timeouts, damaged frames) is given up after this many read timeouts
GIVE_UP_TIMEOUTS = 10


def write_recording(
    root: str | os.PathLike[str],
    camera: CameraModel,
    frames: Iterable[tuple[npt.ArrayLike, float, Mapping[str, Any] | None]],
    *,
    on_frame: Callable[[int], None] | None = None,
) -> int:
    """Write ``frames`` (pixels, timestamp_s, truth) into a new recording at ``root``; the
    number written. ``on_frame(written)`` is called after each."""
    written = 0
    with RecordingWriter(root, camera) as writer:
        for pixels, timestamp_s, truth in frames:
            writer.add(pixels, timestamp_s, truth)
            written += 1
            if on_frame is not None:
                on_frame(written)
    return written


@dataclasses.dataclass(frozen=True)
class DriverRecording:
    written: int
    skipped: int
    camera_id: str


def record_driver(
    driver: Driver,
    root: str | os.PathLike[str],
    *,
    frames: int,
    timeout_s: float,
    default_camera: Callable[[], CameraModel],
    controls: Mapping[str, Any] | None = None,
    on_frame: Callable[[int, int], None] | None = None,
    on_skip: Callable[[DriverError], None] | None = None,
) -> DriverRecording:
    """Open ``driver``, set ``controls``, and write ``frames`` frames into a new recording.

    The recording's camera is the one the source knows (a replayed recording's), else
    ``default_camera()``, at the shape of the first frame. Timestamps start at 0. A read that
    times out or delivers a damaged frame is skipped (``on_skip`` is told) until no frame came
    for :data:`GIVE_UP_TIMEOUTS` read timeouts; ``on_frame(written, skipped)`` follows each
    frame. Any driver or recording failure is raised as a :class:`RecordingError` that says how
    many frames were written (every one of them stays readable).
    """
    written = skipped = 0
    try:
        with driver:
            for name, value in (controls or {}).items():
                driver.set_control(name, value)
            driver.start()
            frame = driver.read(timeout_s)
            camera = driver.camera if isinstance(driver.camera, CameraModel) else default_camera()
            with RecordingWriter(root, camera.with_shape(frame.pixels.shape)) as writer:
                t0 = frame.timestamp_s
                while True:
                    writer.add(frame.pixels, frame.timestamp_s - t0, frame.truth)
                    written += 1
                    if on_frame is not None:
                        on_frame(written, skipped)
                    if written >= frames:
                        break
                    give_up = time.monotonic() + GIVE_UP_TIMEOUTS * timeout_s
                    while True:
                        try:
                            frame = driver.read(timeout_s)
                            break
                        except (FrameTimeout, CorruptFrame) as exc:
                            skipped += 1
                            if on_skip is not None:
                                on_skip(exc)
                            if time.monotonic() > give_up:
                                raise
    except (DriverError, RecordingError) as exc:
        raise RecordingError(f"after {written} frames: {exc}") from exc
    return DriverRecording(written, skipped, driver.camera_id)
