"""Frames straight from a scene: a camera for demos and tests without files.

Each read renders the next frame (``frame_index`` reseeds the noise and drives
``exposure_drift``) at ``fps`` (0: as fast as it renders). :func:`load_scene` reads a scene
JSON file (image objects' paths relative to it); :func:`scene_frames` renders the frames of a
simulated recording (scenes cycled, objects swept in distance, payloads numbered), which
``fzascan record --driver sim`` writes with :func:`drivers.recording.write_recording`.
"""

from __future__ import annotations

import dataclasses
import json
import os
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fzascan.pipeline.sim import Scene, render

from .base import BaseDriver, Frame, FrameTimeout
from .frame_files import FrameFileError, read_frame


class SceneError(ValueError):
    """A scene file that cannot be read, or a scene that cannot be rendered, with the reason."""


def load_scene(path: str | os.PathLike[str]) -> Scene:
    """A scene JSON file; image objects' paths are relative to the file."""
    path = Path(path)

    def load_image(p: str) -> npt.NDArray[np.float64]:
        img = read_frame(path.parent / p)
        return img.astype(np.float64) / float(np.iinfo(img.dtype).max if img.dtype.kind in "ui" else 1.0)

    try:
        return Scene.from_dict(json.loads(path.read_text()), image_loader=load_image)
    except (OSError, ValueError, FrameFileError) as exc:
        raise SceneError(f"{path}: {exc}") from None


def truth_meta(truth: Mapping[str, Any]) -> dict[str, Any]:
    """A rendered frame's ground truth as recordings and results carry it."""
    return {
        "distance_mm": truth["distances_mm"][0],
        "distances_mm": truth["distances_mm"],
        "codes": truth["codes"],
    }


def scene_frames(
    scenes: Sequence[Scene],
    frames: int,
    fps: float,
    sweep_distance_mm: tuple[float, float] | None = None,
    vary_payload: bool = False,
) -> Iterator[tuple[npt.NDArray[Any], float, dict[str, Any]]]:
    """``frames`` rendered frames as (pixels, timestamp_s, truth): the scenes in turn, every
    object moved linearly from ``sweep_distance_mm[0]`` to ``[1]`` over the recording, and
    with ``vary_payload`` every QR payload suffixed with `` #<frame>`` (so each frame's code is
    new). Raises :class:`SceneError` at once for scenes of different cameras, and while
    iterating for a frame that does not render."""
    if not scenes:
        raise SceneError("a simulated recording needs at least one scene")
    if len({s.camera for s in scenes}) != 1:
        raise SceneError("all scenes of one recording must use the same camera")
    if not fps > 0:
        raise SceneError("--fps must be positive")
    return _scene_frames(scenes, frames, fps, sweep_distance_mm, vary_payload)


def _scene_frames(
    scenes: Sequence[Scene],
    frames: int,
    fps: float,
    sweep_distance_mm: tuple[float, float] | None,
    vary_payload: bool,
) -> Iterator[tuple[npt.NDArray[Any], float, dict[str, Any]]]:
    for i in range(frames):
        scene = scenes[i % len(scenes)]
        objects = []
        for obj in scene.objects:
            if sweep_distance_mm is not None:
                lo, hi = sweep_distance_mm
                z = lo + (hi - lo) * (i / (frames - 1) if frames > 1 else 0.0)
                obj = dataclasses.replace(obj, distance_mm=z)
            if vary_payload and obj.kind == "qr":
                obj = dataclasses.replace(obj, payload=f"{obj.payload} #{i}")
            objects.append(obj)
        try:
            frame, truth = render(dataclasses.replace(scene, objects=tuple(objects)), frame_index=i)
        except ValueError as exc:
            raise SceneError(f"frame {i}: {exc}") from None
        yield frame, i / fps, truth_meta(truth)


class SimDriver(BaseDriver):
    controls = frozenset({"frame_rate"})

    def __init__(self, scene: Scene, fps: float = 10.0) -> None:
        super().__init__(camera_id="sim")
        if not fps >= 0:
            raise ValueError(f"sim fps must be >= 0, got {fps}")
        self.scene = scene
        self.camera = scene.camera
        self.fps = fps
        self._next_due = 0.0
        self._index = 0

    def _start(self) -> None:
        self._next_due = time.monotonic()

    def _read(self, deadline: float) -> Frame:
        if self._next_due > deadline:
            time.sleep(max(0.0, deadline - time.monotonic()))
            raise FrameTimeout("sim: no frame within the timeout")
        time.sleep(max(0.0, self._next_due - time.monotonic()))
        frame, truth = render(self.scene, frame_index=self._index)
        self._index += 1
        self._next_due += 1.0 / self.fps if self.fps else 0.0
        return Frame(
            pixels=frame,
            sequence=self.next_sequence(),
            timestamp_s=time.monotonic(),
            camera_id=self.camera_id,
            pixel_format="Mono16",
            truth=truth_meta(truth),
        )

    def _get_control(self, name: str) -> Any:
        return self.fps

    def _set_control(self, name: str, value: Any) -> None:
        self.fps = float(value)
