"""Frames straight from a scene: a camera for demos and tests without files.

Each read renders the next frame (``frame_index`` reseeds the noise and drives
``exposure_drift``) at ``fps`` (0: as fast as it renders).
"""

from __future__ import annotations

import time
from typing import Any

from pipeline.sim import Scene, render

from .base import BaseDriver, Frame, FrameTimeout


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
        meta = {
            "distance_mm": truth["distances_mm"][0],
            "distances_mm": truth["distances_mm"],
            "codes": truth["codes"],
        }
        return Frame(
            pixels=frame,
            sequence=self.next_sequence(),
            timestamp_s=time.monotonic(),
            camera_id=self.camera_id,
            pixel_format="Mono16",
            truth=meta,
        )

    def _get_control(self, name: str) -> Any:
        return self.fps

    def _set_control(self, name: str, value: Any) -> None:
        self.fps = float(value)
