"""One way to build a driver and one way to name a camera model, for the service and the CLI.

:class:`DriverSpec` says which source to open and how (``Settings.driver_spec()`` builds it
from ``FZASCAN_*`` settings, ``fzascan record`` from its flags); :func:`make_driver` builds the
driver it names without opening it. :func:`load_camera` reads a camera given as a preset name
or a camera JSON file; :func:`resolve_camera` picks the camera a driver's frames are scanned
with: the one asked for, else the one the source knows (a recording's manifest, a scene's),
else a default.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Literal

from fzascan.pipeline.optics import PRESETS, CameraModel, get_camera

from .base import Driver

DriverKind = Literal["replay", "sim", "aravis", "v4l2"]
DRIVER_KINDS: tuple[DriverKind, ...] = ("replay", "sim", "aravis", "v4l2")
DEFAULT_V4L2_NODE = "/dev/video0"
DEFAULT_SIM_FPS = 2.0


class CameraError(ValueError):
    """A camera description that is neither a preset nor a readable camera JSON file."""


@dataclasses.dataclass(frozen=True)
class DriverSpec:
    """What :func:`make_driver` needs. ``source`` is a recording directory (replay) or a scene
    JSON file (sim); ``device`` a camera id (aravis) or a device node (v4l2). The camera
    options apply to aravis (``pixel_format`` to v4l2 too); ``None`` keeps the driver's own
    default."""

    kind: DriverKind
    source: Path | None = None
    device: str | None = None
    fps: float | None = None  # replay: None plays the recording's timestamps, 0 as fast as read
    loop: bool = False
    serial: str | None = None
    pixel_format: str | None = None
    roi: tuple[int, int, int, int] | None = None
    sensor_binning: int | None = None
    frame_rate: float | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    throughput_limit_bps: int | None = None
    link_policy: Literal["refuse", "warn", "off"] = "refuse"
    buffers: int = 8
    #: the camera's own automatic exposure and gain: "off" while the service controls them,
    #: "continuous" where the camera does (aravis, v4l2); None leaves the camera as it is
    auto_exposure: Literal["off", "continuous"] | None = None

    def __post_init__(self) -> None:
        if self.kind not in DRIVER_KINDS:
            raise ValueError(f"driver must be one of {', '.join(DRIVER_KINDS)}, got {self.kind!r}")
        if self.kind in ("replay", "sim") and self.source is None:
            what = "a recording directory" if self.kind == "replay" else "a scene JSON file"
            raise ValueError(f"driver {self.kind!r} needs {what} as its source")


def make_driver(spec: DriverSpec) -> Driver:
    """The driver ``spec`` names, not yet opened. Each driver module is imported only when
    named: Aravis needs PyGObject, V4L2 a Linux kernel."""
    if spec.kind == "replay":
        from .replay import ReplayDriver

        assert spec.source is not None  # checked by DriverSpec
        return ReplayDriver(spec.source, fps=spec.fps, loop=spec.loop)
    if spec.kind == "sim":
        from .sim import SimDriver, load_scene

        assert spec.source is not None
        scene = load_scene(spec.source)
        # the scene's own rate where it names one; 0 too falls back: a sim renders no faster
        fps = spec.fps or (None if scene.fps is not None else DEFAULT_SIM_FPS)
        return SimDriver(scene, fps=fps, exposure_us=spec.exposure_us, gain_db=spec.gain_db)
    if spec.kind == "aravis":
        from .aravis import AravisDriver

        binning = spec.sensor_binning
        return AravisDriver(
            spec.device,
            buffers=spec.buffers,
            serial=spec.serial,
            pixel_format=spec.pixel_format,
            roi=spec.roi,
            binning=None if binning is None else (binning, binning),
            frame_rate=spec.frame_rate,
            exposure_us=spec.exposure_us,
            gain_db=spec.gain_db,
            throughput_limit_bps=spec.throughput_limit_bps,
            link_policy=spec.link_policy,
            auto_exposure=spec.auto_exposure,
        )
    from .v4l2 import V4L2Driver

    node = spec.device or DEFAULT_V4L2_NODE
    if spec.pixel_format is None:
        return V4L2Driver(node, auto_exposure=spec.auto_exposure)
    return V4L2Driver(node, pixel_format=spec.pixel_format, auto_exposure=spec.auto_exposure)


def load_camera(spec: str) -> CameraModel:
    """A preset name (``paper-sim``, ``dfm37ux178``) or the path of a camera JSON file."""
    if spec in PRESETS:
        return PRESETS[spec]
    path = Path(spec)
    if not path.is_file():
        raise CameraError(f"camera {spec!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
    try:
        return get_camera(json.loads(path.read_text()))
    except (OSError, ValueError) as exc:
        raise CameraError(f"{spec}: invalid camera description: {exc}") from None


def resolve_camera(driver: Driver, spec: str | None = None, default: str = "dfm37ux178") -> CameraModel:
    """The camera the driver's frames are scanned with: ``spec`` if given, else the camera the
    source knows (a recording's manifest, a scene's), else ``default``."""
    if spec:
        return load_camera(spec)
    camera = driver.camera
    return camera if isinstance(camera, CameraModel) else load_camera(default)
