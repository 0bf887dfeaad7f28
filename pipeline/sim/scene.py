"""Scene descriptions: objects at distances, and the explicit list of effects to simulate."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from ..optics import CameraModel, get_camera

ImageLoader = Callable[[str], npt.NDArray[Any]]

#: The pose keys of a scene object (all 0 by default).
POSE = ("rotation_deg", "tilt_deg", "tilt_axis_deg")
#: Steepest tilt accepted: beyond it the object is nearly edge-on and its strips many.
MAX_TILT_DEG = 80.0


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """One planar object, facing the camera unless it is tilted.

    ``kind`` is ``"qr"`` (``payload``, ``version``, ``ecc``) or ``"image"`` (``image``: a 2-D
    array of brightness in [0, 1]). ``side_mm`` is the object's width (for a QR symbol, with
    its 4-module quiet zone); ``center_mm`` its ``[x, y]`` offset from the optical axis (any
    offset: a part whose pinhole image misses the sensor is out of view, and the render's
    truth says how much, see :func:`pipeline.sim.render.render`); ``distance_mm`` the
    distance of its centre.

    Pose, both about the object's centre, both 0 by default (and then the renderer's path is
    the one of an object facing the camera, unchanged): ``rotation_deg`` turns the object in
    its plane, counterclockwise as it is seen in scene orientation (rows down, as its module
    matrix is printed; 90 is ``np.rot90`` of the matrix); ``tilt_deg`` then turns its plane
    about an axis through the centre, in the plane, at ``tilt_axis_deg`` counterclockwise from
    the x axis: the side of the object to the axis's right (for axis 0, its lower half) moves
    away from the camera by ``sin(tilt)`` times its offset from the axis, and the object's
    distance varies across it.
    """

    kind: str
    distance_mm: float
    side_mm: float
    center_mm: tuple[float, float] = (0.0, 0.0)
    payload: str | None = None
    version: int | None = None
    ecc: str = "M"
    image: npt.NDArray[Any] | None = dataclasses.field(default=None, compare=False, repr=False)
    rotation_deg: float = 0.0
    tilt_deg: float = 0.0
    tilt_axis_deg: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in ("qr", "image"):
            raise ValueError(f"scene object kind must be 'qr' or 'image', got {self.kind!r}")
        for name in ("distance_mm", "side_mm"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"scene object {name} must be a positive number, got {v!r}")
        if self.kind == "qr" and not self.payload:
            raise ValueError("a qr scene object needs a non-empty payload")
        if self.kind == "image":
            if self.image is None or np.ndim(self.image) != 2:
                raise ValueError("an image scene object needs a 2-D image")
        for name in ("rotation_deg", "tilt_axis_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"scene object {name} must be a finite number, got {v!r}")
        t = self.tilt_deg
        if isinstance(t, bool) or not (
            isinstance(t, (int, float)) and math.isfinite(t) and abs(t) <= MAX_TILT_DEG
        ):
            raise ValueError(
                f"scene object tilt_deg must be a number in [-{MAX_TILT_DEG}, {MAX_TILT_DEG}], got {t!r}"
            )
        if t:
            # the nearest point of the tilted object must stay in front of the mask
            rows, cols = self.cells_shape()
            reach = 0.5 * self.side_mm * math.hypot(1.0, rows / cols) * math.sin(math.radians(abs(t)))
            if self.distance_mm - reach <= 0:
                raise ValueError(
                    f"scene object tilted by {t} deg reaches {reach:.1f} mm towards the camera, "
                    f"beyond its distance {self.distance_mm} mm"
                )

    @property
    def posed(self) -> bool:
        """Whether the object is turned in a way the axis-aligned raster cannot render exactly
        (a rotation by other than a multiple of 90 degrees, or any tilt)."""
        return bool(self.tilt_deg) or math.remainder(self.rotation_deg, 90.0) != 0.0

    def cells_shape(self) -> tuple[int, int]:
        """Rows and columns of the object's cells (modules with the quiet zone, or pixels)."""
        if self.kind == "image":
            assert self.image is not None
            shape = np.shape(self.image)
            return int(shape[0]), int(shape[1])
        from .qr import qr_modules  # local: only a tilted code asks before it is rendered

        n = qr_modules(str(self.payload), self.version, self.ecc).shape[0]
        return n, n

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], image_loader: ImageLoader | None = None) -> SceneObject:
        if not isinstance(data, Mapping):
            raise ValueError("each scene object must be a JSON object")
        known = {"kind", "distance_mm", "side_mm", "center_mm", "payload", "version", "ecc", "path", *POSE}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"scene object has unknown keys: {', '.join(unknown)}")
        for key in ("kind", "distance_mm", "side_mm"):
            if key not in data:
                raise ValueError(f"scene object lacks {key!r}")
        image = None
        if data["kind"] == "image":
            if "path" not in data:
                raise ValueError("an image scene object needs a 'path'")
            if image_loader is None:
                raise ValueError("image scene objects need an image loader")
            image = image_loader(str(data["path"]))
        center = data.get("center_mm", (0.0, 0.0))
        if not (isinstance(center, Sequence) and len(center) == 2):
            raise ValueError(f"center_mm must be [x, y], got {center!r}")
        pose = {}
        for key in POSE:
            if key in data:
                v = data[key]
                if isinstance(v, bool) or not isinstance(v, (int, float)):
                    raise ValueError(f"scene object {key} must be a number, got {v!r}")
                pose[key] = float(v)
        return cls(
            **pose,
            kind=str(data["kind"]),
            distance_mm=float(data["distance_mm"]),
            side_mm=float(data["side_mm"]),
            center_mm=(float(center[0]), float(center[1])),
            payload=None if data.get("payload") is None else str(data["payload"]),
            version=None if data.get("version") is None else int(data["version"]),
            ecc=str(data.get("ecc", "M")),
            image=image,
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "kind": self.kind,
            "distance_mm": self.distance_mm,
            "side_mm": self.side_mm,
            "center_mm": list(self.center_mm),
        }
        if self.kind == "qr":
            out.update(payload=self.payload, version=self.version, ecc=self.ecc)
        out.update({key: getattr(self, key) for key in POSE if getattr(self, key)})
        return out


@dataclasses.dataclass(frozen=True)
class Scene:
    """A camera, the objects in front of it, the effects to simulate (in order), a seed, and
    the frame rate of the scene's stream.

    ``fps`` (frames per second, positive; ``None``: not set) is the rate a simulated camera
    streams the scene at unless it is told another, and the rate frame indices become times
    at (a ``light_schedule``'s steps are in seconds of the stream)."""

    camera: CameraModel
    objects: tuple[SceneObject, ...]
    effects: tuple[Mapping[str, Any], ...] = ()
    seed: int = 0
    fps: float | None = None

    def __post_init__(self) -> None:
        if not self.objects:
            raise ValueError("a scene needs at least one object")
        fps = self.fps
        if fps is not None and (
            isinstance(fps, bool) or not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0)
        ):
            raise ValueError(f"scene fps must be a positive number, got {fps!r}")
        from .effects import validate_effects  # local: effects imports nothing from here

        validate_effects(self.effects)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], image_loader: ImageLoader | None = None) -> Scene:
        if not isinstance(data, Mapping):
            raise ValueError("a scene must be a JSON object")
        unknown = sorted(set(data) - {"camera", "objects", "effects", "seed", "fps"})
        if unknown:
            raise ValueError(f"scene has unknown keys: {', '.join(unknown)}")
        objects = data.get("objects")
        if not isinstance(objects, Sequence) or isinstance(objects, (str, bytes)):
            raise ValueError("scene 'objects' must be a list")
        effects = data.get("effects", [])
        if not isinstance(effects, Sequence) or isinstance(effects, (str, bytes)):
            raise ValueError("scene 'effects' must be a list")
        fps = data.get("fps")
        if fps is not None and (isinstance(fps, bool) or not isinstance(fps, (int, float))):
            raise ValueError(f"scene fps must be a positive number, got {fps!r}")
        return cls(
            camera=get_camera(data.get("camera", "paper-sim")),
            objects=tuple(SceneObject.from_dict(o, image_loader) for o in objects),
            effects=tuple(dict(e) if isinstance(e, Mapping) else e for e in effects),
            seed=int(data.get("seed", 0)),
            fps=None if fps is None else float(fps),
        )

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "camera": self.camera.to_dict(),
            "objects": [o.to_dict() for o in self.objects],
            "effects": [dict(e) for e in self.effects],
            "seed": self.seed,
        }
        if self.fps is not None:
            out["fps"] = self.fps
        return out


def qr_scene(
    payload: str,
    distance_mm: float,
    *,
    version: int | None = None,
    ecc: str = "M",
    side_mm: float = 200.0,
    camera: str | Mapping[str, Any] | CameraModel = "paper-sim",
    effects: Sequence[Mapping[str, Any]] = (),
    seed: int = 0,
) -> Scene:
    """A scene of one centred QR symbol: the common case of tests, benchmarks and demos."""
    obj = SceneObject(
        kind="qr", distance_mm=distance_mm, side_mm=side_mm, payload=payload, version=version, ecc=ecc
    )
    return Scene(
        camera=get_camera(camera), objects=(obj,), effects=tuple(dict(e) for e in effects), seed=seed
    )
