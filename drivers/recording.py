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
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from pipeline.optics import CameraModel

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
