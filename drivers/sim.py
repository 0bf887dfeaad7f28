"""Frames straight from a scene: a camera for demos and tests without files.

:class:`SimDriver` streams a scene through a physical sensor (:class:`SensorModel`): the
scene's noise-free shadow is rendered once (and again only when its objects or optics
change), and each frame only scales it by the scene's light, the exposure and the gain, clips
it at the full well, draws shot and read noise in electrons and digitises it. Its controls are
``exposure_us``, ``gain_db`` and ``frame_rate``. :func:`load_scene` reads a scene JSON file
(image objects' paths relative to it); :func:`scene_frames` renders the frames of a simulated
recording (scenes cycled, objects swept in distance, payloads numbered; every frame rendered
with exactly the scene's effects), which ``fzascan record --driver sim`` writes with
:func:`drivers.recording.write_recording`.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from fzascan.pipeline.sim import Scene, render, render_clean
from fzascan.pipeline.sim.effects import EFFECTS, SENSOR_EFFECTS, apply_frame_effects, flicker_gain
from fzascan.pipeline.sim.render import true_camera

from .base import BaseDriver, ControlLimits, Frame, FrameTimeout, UnsupportedControl
from .formats import BITS
from .frame_files import FrameFileError, read_frame

FloatArray = npt.NDArray[np.float32]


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
    *,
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
    return _scene_frames(
        scenes, frames=frames, fps=fps, sweep_distance_mm=sweep_distance_mm, vary_payload=vary_payload
    )


def _scene_frames(
    scenes: Sequence[Scene],
    *,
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


#: Share of full scale the nominal exposure fills at the brightest pixel of the scene's
#: nominal light at 0 dB: room for an exposure controller both ways.
NOMINAL_FILL = 0.8
#: Below this many expected electrons a pixel's shot noise is drawn from the Poisson law,
#: above it from the normal law of the same mean and variance: the two are alike there, and
#: the normal law is several times cheaper to draw.
POISSON_BELOW_ELECTRONS = 100.0
#: Shot-noise sigmas between the brightest pixel's mean and the full well beyond which no
#: pixel is taken to reach the well (a chance far below one in a billion frames).
WELL_MARGIN_SIGMAS = 8.0
#: The frame rate of a scene that sets none, where the driver is given none either.
DEFAULT_FPS = 10.0
#: Fastest frame rate the driver accepts (0: a frame as soon as one is read).
MAX_FPS = 1000.0
#: The unit of each control, for messages.
UNITS = {"exposure_us": "us", "gain_db": "dB", "frame_rate": "fps"}


def _number(v: Any) -> bool:
    return (
        isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) and math.isfinite(v)
    )


@dataclasses.dataclass(frozen=True)
class SensorModel:
    """A monochrome sensor behind the mask, counted in electrons.

    A pixel collects ``light x electrons_per_us x exposure_us`` electrons on average, where
    ``light`` is the scene's light at the pixel relative to its nominal light at the
    brightest pixel (the exposure reference of the rendered shadow); the well holds at most
    ``full_well_electrons``. Shot noise follows the electrons collected (Poisson), the well
    clips them again, and read noise of ``read_noise_electrons`` rms is added after. The
    analogue gain (``gain_db``; amplitude ``10^(gain_db / 20)``) amplifies the charge before
    an ADC of ``bit_depth`` bits whose range is the full well at 0 dB: codes are rounded and
    clipped to ``[0, 2^bit_depth - 1]``, so above 0 dB the ADC clips before the well does.
    There is no black-level offset: read noise below zero reads as code 0.

    :attr:`nominal_exposure_us` fills :data:`NOMINAL_FILL` of full scale at the brightest
    pixel of the scene's nominal light at 0 dB. The defaults are of the order of a
    small-pixel CMOS sensor's datasheet; the ranges are what the driver's controls accept.
    """

    full_well_electrons: float = 15000.0
    read_noise_electrons: float = 2.5
    bit_depth: int = 12
    electrons_per_us: float = 8.0
    exposure_range_us: tuple[float, float] = (10.0, 1_000_000.0)
    gain_range_db: tuple[float, float] = (0.0, 24.0)

    def __post_init__(self) -> None:
        for name in ("full_well_electrons", "electrons_per_us"):
            v = getattr(self, name)
            if not (_number(v) and v > 0):
                raise ValueError(f"sensor {name} must be a positive number, got {v!r}")
        if not (_number(self.read_noise_electrons) and self.read_noise_electrons >= 0):
            raise ValueError(f"sensor read_noise_electrons must be >= 0, got {self.read_noise_electrons!r}")
        if isinstance(self.bit_depth, bool) or not (
            isinstance(self.bit_depth, int) and 1 <= self.bit_depth <= 16
        ):
            raise ValueError(f"sensor bit_depth must be an integer in 1..16, got {self.bit_depth!r}")
        for name, low in (("exposure_range_us", 0.0), ("gain_range_db", -math.inf)):
            lo, hi = getattr(self, name)
            if not (_number(lo) and _number(hi) and low < lo <= hi):
                raise ValueError(
                    f"sensor {name} must be [min, max] with {low:g} < min <= max, got {[lo, hi]!r}"
                )
        lo, hi = self.exposure_range_us
        if not lo <= self.nominal_exposure_us <= hi:
            raise ValueError(
                f"sensor nominal exposure {self.nominal_exposure_us:g} us is outside exposure_range_us [{lo:g}, {hi:g}]"
            )

    @property
    def max_code(self) -> int:
        return int(2**self.bit_depth - 1)

    @property
    def nominal_exposure_us(self) -> float:
        """The exposure that fills :data:`NOMINAL_FILL` of full scale at the brightest pixel
        of the scene's nominal light, at 0 dB."""
        return NOMINAL_FILL * self.full_well_electrons / self.electrons_per_us

    @property
    def pixel_format(self) -> str:
        name = f"Mono{self.bit_depth}"
        return name if name in BITS else ("Mono8" if self.bit_depth <= 8 else "Mono16")

    @property
    def dtype(self) -> type[np.unsignedinteger[Any]]:
        return np.uint8 if self.bit_depth <= 8 else np.uint16

    def adu_per_electron(self, gain_db: float) -> float:
        """Codes per electron at ``gain_db``."""
        return 10.0 ** (gain_db / 20.0) * self.max_code / self.full_well_electrons

    def expose(
        self,
        light: npt.NDArray[np.floating[Any]],
        *,
        exposure_us: float,
        gain_db: float,
        rng: np.random.Generator,
        level: float = 1.0,
        row_gain: npt.NDArray[np.floating[Any]] | None = None,
    ) -> npt.NDArray[np.unsignedinteger[Any]]:
        """One exposure of ``light`` (relative to the nominal light at the brightest pixel),
        scaled by ``level`` and, where given, each row by ``row_gain``: ADC codes."""
        scale = level * self.electrons_per_us * exposure_us
        factor: Any = np.float32(scale)
        if row_gain is not None:
            factor = (scale * np.asarray(row_gain, dtype=np.float64))[:, None].astype(np.float32)
        mean = np.multiply(light, factor, dtype=np.float32)
        full = float(self.full_well_electrons)
        np.maximum(mean, 0.0, out=mean)  # the well fills by the electrons collected, noise and all
        read = self.read_noise_electrons
        low = mean < POISSON_BELOW_ELECTRONS
        peak = float(mean.max()) if mean.size else 0.0
        noise = rng.standard_normal(mean.shape, dtype=np.float32)
        if peak + WELL_MARGIN_SIGMAS * math.sqrt(peak) < full:
            # no pixel can fill the well: shot and read noise are one normal draw of their
            # summed variance (the drawing is most of a frame's cost)
            electrons = mean + np.float32(read * read)
            np.sqrt(electrons, out=electrons)
            electrons *= noise
            electrons += mean
            if low.any():
                count = int(np.count_nonzero(low))
                electrons[low] = rng.poisson(mean[low]) + read * rng.standard_normal(count, dtype=np.float32)
        else:
            electrons = np.sqrt(mean)
            electrons *= noise
            electrons += mean
            if low.any():
                electrons[low] = rng.poisson(mean[low])
            np.clip(electrons, 0.0, full, out=electrons)  # the well
            if read > 0:
                rng.standard_normal(dtype=np.float32, out=noise)
                noise *= np.float32(read)
                electrons += noise
        electrons *= np.float32(self.adu_per_electron(gain_db))
        np.rint(electrons, out=electrons)
        np.clip(electrons, 0.0, float(self.max_code), out=electrons)
        return electrons.astype(self.dtype)


#: Light effects of a fixed pattern, applied once to the rendered shadow (where nothing that
#: changes from frame to frame comes before them in the scene's list).
STATIC_LIGHT = frozenset({"vignetting", "ambient_light"})
#: Light effects that scale the whole frame by a factor that changes over time: their product
#: scales each frame's light. A factor of the whole frame commutes with the linear light
#: effects, so their place in the list does not matter.
LIGHT_GAINS = frozenset({"light_schedule", "exposure_drift"})


def _params(effect: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in effect.items() if k != "name"}


@dataclasses.dataclass(frozen=True)
class LightPlan:
    """How :class:`SimDriver` applies a scene's frame effects.

    ``static``: once, to the rendered shadow (``vignetting``, ``ambient_light``);
    ``per_frame``: to each frame, in the scene's order (``flicker``, which depends on the
    frame's time and exposure, and what follows it); ``gains``: a factor of each frame's
    light (``light_schedule``, ``exposure_drift``); ``replaced``: the scene's noise and ADC
    effects (:data:`~pipeline.sim.effects.SENSOR_EFFECTS`), which the driver's
    :class:`SensorModel` stands in for, so they are not applied.
    """

    static: tuple[Mapping[str, Any], ...] = ()
    per_frame: tuple[Mapping[str, Any], ...] = ()
    gains: tuple[Mapping[str, Any], ...] = ()
    replaced: tuple[str, ...] = ()

    @classmethod
    def of(cls, effects: Sequence[Mapping[str, Any]]) -> LightPlan:
        static: list[Mapping[str, Any]] = []
        per_frame: list[Mapping[str, Any]] = []
        gains: list[Mapping[str, Any]] = []
        replaced: list[str] = []
        for effect in effects:
            name = effect["name"]
            if EFFECTS[name].stage != "frame":
                continue
            if name in SENSOR_EFFECTS:
                replaced.append(name)
            elif name in LIGHT_GAINS:
                gains.append(effect)
            elif name in STATIC_LIGHT and not per_frame:
                static.append(effect)
            else:
                per_frame.append(effect)
        return cls(tuple(static), tuple(per_frame), tuple(gains), tuple(replaced))

    def names(self) -> dict[str, list[str]]:
        """The effects' names by how they are applied."""
        return {
            "static": [e["name"] for e in self.static],
            "per_frame": [e["name"] for e in self.per_frame],
            "gains": [e["name"] for e in self.gains],
            "replaced": list(self.replaced),
        }


def _render_key(scene: Scene, plan: LightPlan) -> tuple[Any, ...]:
    """What the rendered shadow depends on: the camera, the objects (an image object by its
    array's identity: its image is not part of its equality), the optics and object effects
    and the static light effects."""
    shaping = tuple(dict(e) for e in scene.effects if EFFECTS[e["name"]].stage != "frame")
    objects = tuple((obj, id(obj.image)) for obj in scene.objects)
    return (scene.camera, objects, shaping, tuple(dict(e) for e in plan.static))


@dataclasses.dataclass(frozen=True)
class _Shadow:
    """A scene with its rendered light (read-only, relative to the exposure reference)."""

    scene: Scene  # holds the image arrays the key names by identity
    plan: LightPlan
    key: tuple[Any, ...]
    light: FloatArray
    truth: Mapping[str, Any]
    #: what the frame effects read of the optics: the camera, the true mask distance and offset
    optics: Mapping[str, Any]


def _shadow(scene: Scene, previous: _Shadow | None) -> _Shadow:
    """``scene``'s shadow: ``previous``'s light where the render depends on nothing that
    changed, else rendered afresh (:class:`SceneError` if it does not render)."""
    plan = LightPlan.of(scene.effects)
    key = _render_key(scene, plan)
    truth = truth_meta(
        {
            "distances_mm": [o.distance_mm for o in scene.objects],
            "codes": [o.payload for o in scene.objects if o.kind == "qr"],
        }
    )
    cam, ocfg = true_camera(scene)
    optics = {
        "camera": scene.camera,
        "mask_distance_mm": cam.mask_distance_mm,
        "mask_offset_mm": ocfg.mask_offset_mm,
    }
    if previous is not None and previous.key == key:
        return _Shadow(scene, plan, key, previous.light, truth, optics)
    try:
        clean, _ = render_clean(scene)
    except ValueError as exc:
        raise SceneError(f"scene does not render: {exc}") from None
    ctx: dict[str, Any] = {**optics, "frame_index": 0, "drift_seed": scene.seed}
    lit = apply_frame_effects(clean, plan.static, rng=np.random.default_rng(scene.seed), ctx=ctx)
    # the exposure reference: the clean shadow's maximum, raised by the ambient light, as the
    # renderer's full scale is
    reference = float(ctx["full_scale"])
    light = (lit / reference if reference > 0 else np.zeros_like(lit)).astype(np.float32)
    light.setflags(write=False)
    return _Shadow(scene, plan, key, light, truth, optics)


class SimDriver(BaseDriver):
    """A camera that streams a scene through a :class:`SensorModel`.

    The scene's noise-free shadow is rendered once, when the driver opens (and by
    :meth:`set_scene` when the objects, optics or fixed light effects change); each frame then
    only scales it and goes through the sensor, so a read costs a small fraction of a render.
    How each of the scene's frame effects is applied is its :class:`LightPlan`: the light
    effects as the scene lists them, ``flicker`` with the frame's own exposure and stream time
    in place of its ``exposure_us`` and ``frame_rate_hz``, ``light_schedule`` at the stream's
    time; the noise and ADC effects not at all (the sensor model is the frame's noise and
    ADC).

    Controls: ``exposure_us`` and ``gain_db`` (within the sensor's ranges; default the
    nominal exposure and 0 dB) and ``frame_rate`` (``fps``: the argument, else the scene's
    ``fps``, else :data:`DEFAULT_FPS`; 0: a frame as soon as one is read). A change takes
    effect on the next frame exposed, and each frame records its own exposure and gain.

    Frame ``k`` of a stream is exposed at stream time ``k / fps`` (the rate in force: a change
    of rate continues from the frame before it); a reader that falls behind gets the frames
    it missed at once, on the same grid, so a frame's time never depends on when it was read.
    At rate 0 the stream time is the time since the start at the exposure. Each start begins
    a new stream, at time 0 and frame index 0 (which seeds the noise). The frame's truth
    adds ``stream_time_s`` and ``light_level`` (the product of the light gains) to the
    scene's.
    """

    controls = frozenset({"frame_rate", "exposure_us", "gain_db"})

    def __init__(
        self,
        scene: Scene,
        *,
        fps: float | None = None,
        exposure_us: float | None = None,
        gain_db: float | None = None,
        sensor: SensorModel | None = None,
    ) -> None:
        super().__init__(camera_id="sim")
        rate = (DEFAULT_FPS if scene.fps is None else scene.fps) if fps is None else fps
        if not (_number(rate) and 0 <= rate <= MAX_FPS):
            raise ValueError(f"sim fps must be in [0, {MAX_FPS:g}], got {rate}")
        self.sensor = SensorModel() if sensor is None else sensor
        self.camera = scene.camera
        self._fps = float(rate)
        self._exposure_us = self._checked(
            "exposure_us", self.sensor.nominal_exposure_us if exposure_us is None else exposure_us
        )
        self._gain_db = self._checked("gain_db", 0.0 if gain_db is None else gain_db)
        self._scene = scene
        self._shadow: _Shadow | None = None
        self._state = threading.Lock()  # the controls and the scene, set from any thread
        self._t0 = 0.0
        self._index = 0
        self._last: tuple[float, int] | None = None  # the previous frame's stream time and index
        self._anchor: tuple[float, int, float] | None = None  # time, index and rate of the grid

    @property
    def fps(self) -> float:
        return self._fps

    @property
    def scene(self) -> Scene:
        return self._scene

    def set_scene(self, scene: Scene) -> None:
        """Stream ``scene`` from the next frame exposed. Its shadow is rendered here, in the
        caller's thread, and only where its objects, optics or fixed light effects differ from
        the current scene's, so that a read never waits for a render. The camera stays."""
        if scene.camera != self.camera:
            raise SceneError("a sim driver's scene keeps its camera; open another driver for another camera")
        shadow = _shadow(scene, self._shadow)
        with self._state:
            self._scene, self._shadow = scene, shadow

    def _open(self) -> None:
        if self._shadow is None or self._shadow.scene is not self._scene:
            self.set_scene(self._scene)

    def _start(self) -> None:
        self._t0 = time.monotonic()
        self._index = 0
        self._last = None
        self._anchor = None

    def _scheduled(self, fps: float) -> tuple[float, tuple[float, int, float]] | None:
        """The stream time of the next frame's exposure on the grid of rate ``fps`` and that
        grid; ``None`` at rate 0."""
        if fps <= 0:
            return None
        grid = self._anchor
        if grid is None or grid[2] != fps:
            grid = (0.0, 0, fps) if self._last is None else (self._last[0], self._last[1], fps)
        return grid[0] + (self._index - grid[1]) / fps, grid

    def _read(self, deadline: float) -> Frame:
        with self._state:
            fps = self._fps
        scheduled = self._scheduled(fps)
        if scheduled is None:
            t, grid = time.monotonic() - self._t0, None
        else:
            t, grid = scheduled
            due = self._t0 + t
            if due > deadline:
                time.sleep(max(0.0, deadline - time.monotonic()))
                raise FrameTimeout("sim: no frame within the timeout")
            time.sleep(max(0.0, due - time.monotonic()))
        with self._state:
            shadow, exposure_us, gain_db = self._shadow, self._exposure_us, self._gain_db
        if shadow is None:  # opened before a scene was set: cannot happen through open()
            raise SceneError("sim: no scene rendered")
        index = self._index
        pixels, level = self._expose(
            shadow, index=index, time_s=t, fps=fps, exposure_us=exposure_us, gain_db=gain_db
        )
        self._index, self._last, self._anchor = index + 1, (t, index), grid
        return Frame(
            pixels=pixels,
            sequence=self.next_sequence(),
            timestamp_s=time.monotonic(),
            camera_id=self.camera_id,
            pixel_format=self.sensor.pixel_format,
            exposure_us=exposure_us,
            gain_db=gain_db,
            truth={**shadow.truth, "stream_time_s": t, "light_level": level},
        )

    def _expose(
        self,
        shadow: _Shadow,
        *,
        index: int,
        time_s: float,
        fps: float,
        exposure_us: float,
        gain_db: float,
    ) -> tuple[npt.NDArray[Any], float]:
        """Frame ``index``'s codes at ``time_s`` and the light's level (the gains' product)."""
        scene = shadow.scene
        rng = np.random.default_rng([scene.seed, index])
        ctx: dict[str, Any] = {
            **shadow.optics,
            "frame_index": index,
            "drift_seed": scene.seed,
            "time_s": time_s,
            "fps": fps,
            "exposure_us": exposure_us,
            "units": "light",
            "full_scale": 1.0,
        }
        level = 1.0
        for effect in shadow.plan.gains:
            unit = np.ones((1, 1))
            level *= float(EFFECTS[effect["name"]].fn(unit, rng, ctx, **_params(effect))[0, 0])
        light: npt.NDArray[np.floating[Any]] = shadow.light
        row_gain: npt.NDArray[np.floating[Any]] | None = None
        for effect in shadow.plan.per_frame:
            if effect["name"] == "flicker":
                gain = self._flicker(effect, rows=light.shape[0], time_s=time_s, exposure_us=exposure_us)
                if light is shadow.light:
                    row_gain = gain  # folded into the exposure's scale
                else:
                    light = light * gain[:, None]
                continue
            if row_gain is not None:
                light, row_gain = light * row_gain[:, None], None
            light = EFFECTS[effect["name"]].fn(light, rng, ctx, **_params(effect))
        pixels = self.sensor.expose(
            light, exposure_us=exposure_us, gain_db=gain_db, rng=rng, level=level, row_gain=row_gain
        )
        return pixels, level

    @staticmethod
    def _flicker(
        effect: Mapping[str, Any], *, rows: int, time_s: float, exposure_us: float
    ) -> npt.NDArray[np.floating[Any]]:
        """The flicker's row gains for an exposure of ``exposure_us`` from ``time_s``."""
        params = {k: p.default for k, p in EFFECTS["flicker"].params.items() if p.default is not None}
        params.update(_params(effect))
        return flicker_gain(
            rows,
            mains_hz=float(params["mains_hz"]),
            depth=float(params["depth"]),
            harmonics=params["harmonics"],
            harmonic_phases_deg=params["harmonic_phases_deg"],
            line_time_us=float(params["line_time_us"]),
            exposure_us=exposure_us,
            start_s=time_s,
            phase_deg=float(params["phase_deg"]),
        )

    # controls
    def _range(self, name: str) -> tuple[float, float]:
        if name == "exposure_us":
            return self.sensor.exposure_range_us
        if name == "gain_db":
            return self.sensor.gain_range_db
        return (0.0, MAX_FPS)

    def _checked(self, name: str, value: Any) -> float:
        lo, hi = self._range(name)
        if not (_number(value) and lo <= value <= hi):
            raise UnsupportedControl(
                f"{self.camera_id}: {name} {value!r} is outside its range [{lo:g}, {hi:g}] {UNITS[name]}"
            )
        return float(value)

    def _control_limits(self, name: str) -> ControlLimits:
        lo, hi = self._range(name)
        return ControlLimits(lo, hi, writable=True)

    def _get_control(self, name: str) -> Any:
        with self._state:
            return {"exposure_us": self._exposure_us, "gain_db": self._gain_db, "frame_rate": self._fps}[name]

    def _set_control(self, name: str, value: Any) -> None:
        checked = self._checked(name, value)
        with self._state:
            if name == "exposure_us":
                self._exposure_us = checked
            elif name == "gain_db":
                self._gain_db = checked
            else:
                self._fps = checked
