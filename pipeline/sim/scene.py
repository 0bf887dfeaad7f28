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


@dataclasses.dataclass(frozen=True)
class SceneObject:
    """One planar object facing the camera.

    ``kind`` is ``"qr"`` (``payload``, ``version``, ``ecc``) or ``"image"`` (``image``: a 2-D
    array of brightness in [0, 1]). ``side_mm`` is the object's width (for a QR symbol, with
    its 4-module quiet zone); ``center_mm`` its ``[x, y]`` offset from the optical axis.
    """

    kind: str
    distance_mm: float
    side_mm: float
    center_mm: tuple[float, float] = (0.0, 0.0)
    payload: str | None = None
    version: int | None = None
    ecc: str = "M"
    image: npt.NDArray[Any] | None = dataclasses.field(default=None, compare=False, repr=False)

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

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], image_loader: ImageLoader | None = None) -> SceneObject:
        if not isinstance(data, Mapping):
            raise ValueError("each scene object must be a JSON object")
        known = {"kind", "distance_mm", "side_mm", "center_mm", "payload", "version", "ecc", "path"}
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
        return cls(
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
        return out


@dataclasses.dataclass(frozen=True)
class Scene:
    """A camera, the objects in front of it, the effects to simulate (in order) and a seed."""

    camera: CameraModel
    objects: tuple[SceneObject, ...]
    effects: tuple[Mapping[str, Any], ...] = ()
    seed: int = 0

    def __post_init__(self) -> None:
        if not self.objects:
            raise ValueError("a scene needs at least one object")
        from .effects import validate_effects  # local: effects imports nothing from here

        validate_effects(self.effects)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], image_loader: ImageLoader | None = None) -> Scene:
        if not isinstance(data, Mapping):
            raise ValueError("a scene must be a JSON object")
        unknown = sorted(set(data) - {"camera", "objects", "effects", "seed"})
        if unknown:
            raise ValueError(f"scene has unknown keys: {', '.join(unknown)}")
        objects = data.get("objects")
        if not isinstance(objects, Sequence) or isinstance(objects, (str, bytes)):
            raise ValueError("scene 'objects' must be a list")
        effects = data.get("effects", [])
        if not isinstance(effects, Sequence) or isinstance(effects, (str, bytes)):
            raise ValueError("scene 'effects' must be a list")
        return cls(
            camera=get_camera(data.get("camera", "paper-sim")),
            objects=tuple(SceneObject.from_dict(o, image_loader) for o in objects),
            effects=tuple(dict(e) if isinstance(e, Mapping) else e for e in effects),
            seed=int(data.get("seed", 0)),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera": self.camera.to_dict(),
            "objects": [o.to_dict() for o in self.objects],
            "effects": [dict(e) for e in self.effects],
            "seed": self.seed,
        }


def qr_scene(
    payload: str,
    distance_mm: float,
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
