"""Named, parameterised effects, applied in the order a scene lists them.

An effect belongs to one stage of the simulation:

``optics``  changes the shadow the mask casts: ``binary_mask``, ``finite_aperture``,
            ``broadband``, ``pixel_integration``, ``mask_misalignment``. These only set
            fields of :class:`OpticsConfig`; the renderer builds the kernel from it.
``object``  changes the pinhole image before it is convolved: ``display_pixels``,
            ``motion_blur``, ``screen`` (which also lights the room and fixes the
            exposure reference the frame effects see).
``frame``   acts on the sensor frame: ``vignetting``, ``ambient_light``, ``flicker``,
            ``exposure_drift``, ``light_schedule``, ``shot_noise``, ``read_noise``,
            ``gaussian_noise``, ``saturation``, ``quantize``, ``black_level``.

An effect a scene does not name is never called, so it costs nothing. Unknown names, bad
parameters and impossible orders (``black_level`` before ``quantize``) are refused with a
message naming them.

Frame effects share a context: ``full_scale`` is the clean frame's maximum (the exposure
reference that noise and the ADC refer to; ambient light raises it, as exposure control would), ``units`` becomes ``"adu"`` after ``quantize``,
``frame_index`` numbers frames of a recording (for ``exposure_drift``; with ``fps``, or
``time_s`` where a stream gives it, the time of ``light_schedule``).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.floating[Any]]


@dataclasses.dataclass(frozen=True)
class Param:
    kind: type
    default: Any = None  # None: required
    check: Callable[[Any], bool] = lambda v: True
    rule: str = ""


@dataclasses.dataclass(frozen=True)
class Effect:
    stage: str
    fn: Callable[..., Any]
    params: Mapping[str, Param]
    doc: str
    #: parameters of which a scene must name exactly one (each then has a default of its own)
    one_of: tuple[str, ...] = ()


@dataclasses.dataclass
class OpticsConfig:
    """What the optics-stage effects ask of the shadow kernel."""

    mask: str = "gabor"
    harmonics: int = 0  # binary mask: odd harmonics kept (0: up to the sampling limit)
    aperture_radius_mm: float | None = None
    band_nm: tuple[float, float] | None = None
    band_step_nm: float = 10.0
    pixel_integration: bool = False
    fill_factor: float = 1.0
    shift_mm: tuple[float, float] = (0.0, 0.0)
    rotation_deg: float = 0.0
    distance_error: float = 0.0

    @property
    def mask_offset_mm(self) -> tuple[float, float]:
        """The mask centre's offset on the sensor axes, after the rotation about the
        sensor centre (a radially symmetric mask is unchanged by rotating it about itself)."""
        t = math.radians(self.rotation_deg)
        sx, sy = self.shift_mm
        return (sx * math.cos(t) - sy * math.sin(t), sx * math.sin(t) + sy * math.cos(t))


@dataclasses.dataclass
class ObjectConfig:
    """What the object-stage effects ask of the pinhole image."""

    display_pitch_mm: float | None = None
    display_fill: float = 1.0
    blur_length_mm: float = 0.0
    blur_length_modules: float = 0.0
    blur_angle_deg: float = 0.0
    #: the objects are shown on a self-lit screen (the ``screen`` effect); None: printed
    screen: ScreenConfig | None = None

    def blur_mm(self, side_mm: float, cells: int) -> float:
        """The motion's length in the object plane for an object ``side_mm`` wide of
        ``cells`` modules (quiet zone included) or image pixels."""
        return self.blur_length_mm or self.blur_length_modules * side_mm / cells


EFFECTS: dict[str, Effect] = {}


def _effect(
    name: str, *, stage: str, doc: str, one_of: tuple[str, ...] = (), **params: Param
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    def register(fn: Callable[..., Any]) -> Callable[..., Any]:
        EFFECTS[name] = Effect(stage, fn, params, doc, one_of)
        return fn

    return register


def _pos(v: Any) -> bool:
    return math.isfinite(v) and v > 0


def _nonneg(v: Any) -> bool:
    return math.isfinite(v) and v >= 0


def _unit(v: Any) -> bool:
    return math.isfinite(v) and 0 < v <= 1


def _pair(v: Any) -> bool:
    return (
        isinstance(v, Sequence)
        and len(v) == 2
        and all(isinstance(x, (int, float)) and math.isfinite(x) for x in v)
    )


# -- optics --------------------------------------------------------------------------------
@_effect(
    "binary_mask",
    stage="optics",
    doc="the fabricated binary FZP (transmission 0/1) instead of the Gabor plate, as its odd "
    "harmonics cos((2k+1) pi r^2/r1'^2); `harmonics` 0 keeps all below the sampling limit",
    harmonics=Param(int, default=0, check=lambda v: 0 <= v <= 200, rule="an integer in 0..200"),
)
def binary_mask(cfg: OpticsConfig, *, harmonics: int = 0) -> None:
    cfg.mask = "binary"
    cfg.harmonics = harmonics


@_effect(
    "finite_aperture",
    stage="optics",
    doc="an opaque surround beyond the mask radius `radius_mm` (its shadow is magnified too)",
    radius_mm=Param(float, check=_pos, rule="a positive number"),
)
def finite_aperture(cfg: OpticsConfig, *, radius_mm: float) -> None:
    cfg.aperture_radius_mm = radius_mm


@_effect(
    "broadband",
    stage="optics",
    doc="Fresnel diffraction of the mask over d for a wavelength band: fringe contrast at "
    "frequency rho scaled by the band average of cos(pi lambda L rho^2), L = d (1 + d/z)",
    band_nm=Param(
        list, default=[440.0, 700.0], check=lambda v: _pair(v) and 0 < v[0] <= v[1], rule="[min, max] nm"
    ),
    step_nm=Param(float, default=10.0, check=_pos, rule="a positive number"),
)
def broadband(cfg: OpticsConfig, *, band_nm: Sequence[float] = (440.0, 700.0), step_nm: float = 10.0) -> None:
    cfg.band_nm = (float(band_nm[0]), float(band_nm[1]))
    cfg.band_step_nm = step_nm


@_effect(
    "pixel_integration",
    stage="optics",
    doc="each pixel integrates the shadow over its area (`fill_factor` of the pitch per axis) "
    "instead of sampling it at its centre",
    fill_factor=Param(float, default=1.0, check=_unit, rule="in (0, 1]"),
)
def pixel_integration(cfg: OpticsConfig, *, fill_factor: float = 1.0) -> None:
    cfg.pixel_integration = True
    cfg.fill_factor = fill_factor


@_effect(
    "mask_misalignment",
    stage="optics",
    doc="mask offset `shift_mm` [x, y], rotation about the sensor centre `rotation_deg`, and "
    "a relative error `distance_error` of the true mask-sensor distance against the model",
    shift_mm=Param(list, default=[0.0, 0.0], check=_pair, rule="[x, y] in mm"),
    rotation_deg=Param(float, default=0.0, check=math.isfinite, rule="a finite number"),
    distance_error=Param(
        float, default=0.0, check=lambda v: math.isfinite(v) and -0.5 < v < 0.5, rule="in (-0.5, 0.5)"
    ),
)
def mask_misalignment(
    cfg: OpticsConfig,
    *,
    shift_mm: Sequence[float] = (0.0, 0.0),
    rotation_deg: float = 0.0,
    distance_error: float = 0.0,
) -> None:
    cfg.shift_mm = (float(shift_mm[0]), float(shift_mm[1]))
    cfg.rotation_deg = rotation_deg
    cfg.distance_error = distance_error


# -- object --------------------------------------------------------------------------------
@_effect(
    "display_pixels",
    stage="object",
    doc="the code shown on a monitor: pixels of `pitch_mm` in the object plane, each lit over "
    "`fill` of its area (the black matrix between them is dark)",
    pitch_mm=Param(float, check=_pos, rule="a positive number"),
    fill=Param(float, default=0.8, check=_unit, rule="in (0, 1]"),
)
def display_pixels(cfg: ObjectConfig, *, pitch_mm: float, fill: float = 0.8) -> None:
    cfg.display_pitch_mm = pitch_mm
    cfg.display_fill = fill


@_effect(
    "motion_blur",
    stage="object",
    doc="uniform linear motion of every object during the exposure, parallel to the sensor: "
    "`length_mm` in the object plane, or `length_modules` of each code's modules (one of "
    "the two), at `angle_deg` counterclockwise from the x axis as the scene is seen; the "
    "object is rendered exactly at time samples 1/4 pixel apart along the path and averaged",
    one_of=("length_mm", "length_modules"),
    length_mm=Param(float, default=0.0, check=_nonneg, rule="a number >= 0"),
    length_modules=Param(float, default=0.0, check=_nonneg, rule="a number >= 0"),
    angle_deg=Param(float, default=0.0, check=math.isfinite, rule="a finite number"),
)
def motion_blur(
    cfg: ObjectConfig, *, length_mm: float = 0.0, length_modules: float = 0.0, angle_deg: float = 0.0
) -> None:
    cfg.blur_length_mm = length_mm
    cfg.blur_length_modules = length_modules
    cfg.blur_angle_deg = angle_deg


#: Spacing of the time samples of a motion, in sensor pixels.
MOTION_STEP_PX = 0.25


def motion_offsets(length_mm: float, *, angle_deg: float, scale: float, pitch_mm: float) -> FloatArray:
    """Displacements ``[x, y]`` (mm, object plane, y down as the scene is seen) of the object
    at the midpoints of equal parts of the exposure, for a uniform motion of ``length_mm``
    centred on the object's position: at most :data:`MOTION_STEP_PX` apart on the sensor,
    where ``scale`` maps object millimetres to sensor millimetres. One zero offset without
    motion."""
    length_px = length_mm * scale / pitch_mm
    if not length_px > 0:
        return np.zeros((1, 2))
    n = min(4096, math.ceil(length_px / MOTION_STEP_PX))
    s = (np.arange(n) + 0.5) / n - 0.5  # midpoint rule: the exposure's mean, not its ends twice
    t = math.radians(angle_deg)
    return np.stack([s * length_mm * math.cos(t), -s * length_mm * math.sin(t)], axis=1)


@dataclasses.dataclass(frozen=True)
class ScreenConfig:
    """What the ``screen`` effect asks of the render: the display's light, the glare spot on
    its glass and the room around it (the model is :func:`screen`'s)."""

    brightness: float = 1.0
    black_level: float = 0.003
    black_rise: float = 0.01
    room_light: float = 1.0
    glare_area: float = 0.0
    glare_center: tuple[float, float] = (0.0, 0.0)
    glare_intensity: float = 1.0

    def black_at(self, cos_view: float) -> float:
        """The display's black relative to its white, seen at the viewing angle whose cosine
        is ``cos_view``: ``black_level + black_rise sin^2``."""
        return self.black_level + self.black_rise * max(0.0, 1.0 - cos_view * cos_view)

    def emission(self, cells: FloatArray, cos_view: float) -> FloatArray:
        """The light of cells (1 white, 0 black) shown at the backlight's brightness: white at
        ``brightness``, black at ``brightness`` times the black level."""
        black = self.black_at(cos_view)
        return self.brightness * (black + (1.0 - black) * cells)

    @property
    def glare(self) -> bool:
        return self.glare_area > 0

    def glare_sigma_mm(self, width_mm: float, height_mm: float) -> float:
        """The Gaussian spot's standard deviation: its half-maximum contour, a circle of radius
        ``sigma sqrt(2 ln 2)``, encloses ``glare_area`` of the object's ``width x height``."""
        return math.sqrt(self.glare_area * width_mm * height_mm / (2.0 * math.pi * math.log(2.0)))


def _glare_centre(v: Any) -> bool:
    return _pair(v) and all(-0.5 <= x <= 0.5 for x in v)


@_effect(
    "screen",
    stage="object",
    doc="the code on a phone's self-lit screen in a lit room: white at `brightness` of the "
    "display's full white, black at `black_level` + `black_rise` sin^2(viewing angle) of white, "
    "through a pixel grid of `pitch_mm` lit over `fill` (display_pixels' model); a lamp's glare "
    "on the glass, a Gaussian spot at `glare_center` [u, v] (object widths from its centre) "
    "whose half-maximum contour covers `glare_area` of the object, peak `glare_intensity` times "
    "the full-brightness white; the room's light at `room_light` times the full-brightness "
    "objects' mean signal, and the exposure reference fixed at the full-brightness frame in the "
    "room (list shot_noise / read_noise after it: a dim screen then gives fewer photons)",
    brightness=Param(float, default=1.0, check=_unit, rule="in (0, 1]"),
    black_level=Param(
        float, default=0.003, check=lambda v: math.isfinite(v) and 0 <= v < 1, rule="in [0, 1)"
    ),
    black_rise=Param(float, default=0.01, check=lambda v: math.isfinite(v) and 0 <= v < 1, rule="in [0, 1)"),
    pitch_mm=Param(float, default=0.06, check=_pos, rule="a positive number"),
    fill=Param(float, default=0.7, check=_unit, rule="in (0, 1]"),
    room_light=Param(float, default=1.0, check=_nonneg, rule="a number >= 0"),
    glare_area=Param(float, default=0.0, check=lambda v: math.isfinite(v) and 0 <= v <= 1, rule="in [0, 1]"),
    glare_center=Param(list, default=[0.0, 0.0], check=_glare_centre, rule="[u, v], each in [-0.5, 0.5]"),
    glare_intensity=Param(float, default=1.0, check=_pos, rule="a positive number"),
)
def screen(
    cfg: ObjectConfig,
    *,
    brightness: float = 1.0,
    black_level: float = 0.003,
    black_rise: float = 0.01,
    pitch_mm: float = 0.06,
    fill: float = 0.7,
    room_light: float = 1.0,
    glare_area: float = 0.0,
    glare_center: Sequence[float] = (0.0, 0.0),
    glare_intensity: float = 1.0,
) -> None:
    """The objects shown on a self-lit display (a phone's screen) in a lit room.

    Emission. The display emits the cells (1 white, 0 black) at the backlight's
    ``brightness`` of its full white: a white cell at ``brightness``, a dark one at
    ``brightness`` times the display's black level ``k = black_level + black_rise sin^2 theta``
    relative to white. The black is backlight leaking through closed pixels (an LCD's is a few
    tenths of a per cent of white head-on and grows off-axis; an OLED's is near 0), so it
    dims with the backlight. ``theta`` is the viewing angle of the object's centre: between
    the screen's normal and the line from its centre to the camera, so it grows with the
    object's tilt and its offset from the axis. The white is taken independent of the angle.

    Pixel grid. The light passes the display's pixels, ``pitch_mm`` apart in the object plane
    and each lit over ``fill`` of its area (the black matrix between them dark):
    ``display_pixels``' model and fields, so a white area's mean light at full brightness
    is ``fill``; "white" below means that.

    Glare. A lamp's specular reflection on the cover glass, smoothed by the lamp's diffuser
    and the glass's smudges: a Gaussian spot added to the object image, centred at
    ``glare_center`` [u, v] (in the object's widths and heights from its centre, along its
    columns and rows as its cells are printed, so it stays on the same modules whatever the
    pose), with a peak of ``glare_intensity`` times the full-brightness white and a
    half-maximum contour (where it washes the modules out most) enclosing ``glare_area`` of
    the object's area; 0 draws none. It is room light reflected, so it neither dims with the
    backlight nor passes the pixel grid; it is drawn over the object's area only (the rest of
    the glass is not in the scene) and does not follow a ``motion_blur`` (a mirror moving in
    its own plane does not move the lamp's image).

    Room and exposure. The room's light that reaches the sensor but that the screen does not
    emit (walls, ceiling, the kiosk's lamp: an extended source, whose shadow has no fringes)
    is uniform on the sensor at ``room_light`` times the mean signal of the objects at full
    brightness without glare, whatever the brightness. The camera's exposure and gain are
    set once, for the room with the screen at full brightness: the frame effects' exposure
    reference (``full_scale``) is the maximum of that frame (the objects at full brightness,
    no glare, plus the room light), not of the frame rendered. The sensor's photons and
    electrons at full scale (``shot_noise``, ``read_noise``) are then a fixed budget: a dim
    screen gives the code fewer photons and fewer ADC codes over the same room light and
    sensor noise, so its fringes' contrast against the noise falls, and a glare spot's light
    adds above the reference, where it can clip. (``gaussian_noise``, at a ratio to the
    frame's own fringes, would cancel the brightness: pair this effect with the sensor's noise.)
    """
    cfg.display_pitch_mm = pitch_mm
    cfg.display_fill = fill
    cfg.screen = ScreenConfig(
        brightness=brightness,
        black_level=black_level,
        black_rise=black_rise,
        room_light=room_light,
        glare_area=glare_area,
        glare_center=(float(glare_center[0]), float(glare_center[1])),
        glare_intensity=glare_intensity,
    )


# -- frame ---------------------------------------------------------------------------------
@_effect(
    "vignetting",
    stage="frame",
    doc="cos^power obliquity of the light reaching each pixel from the mask (power 4: cos^4)",
    power=Param(float, default=4.0, check=_nonneg, rule="a number >= 0"),
)
def vignetting(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, power: float = 4.0
) -> FloatArray:
    cam = ctx["camera"]
    rows, cols = frame.shape
    ox, oy = ctx["mask_offset_mm"]
    y = (np.arange(rows) - (rows - 1) / 2) * cam.pitch_mm - oy
    x = (np.arange(cols) - (cols - 1) / 2) * cam.pitch_mm - ox
    d = ctx["mask_distance_mm"]
    cos2 = d * d / (d * d + y[:, None] ** 2 + x[None, :] ** 2)  # cos^2 of the obliquity
    return frame * cos2 ** (power / 2)


@_effect(
    "ambient_light",
    stage="frame",
    doc="uniform light that does not pass the mask's zones: `fraction` of the mean signal",
    fraction=Param(float, check=_nonneg, rule="a number >= 0"),
)
def ambient_light(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, fraction: float
) -> FloatArray:
    extra = fraction * float(np.mean(frame))
    # the camera's exposure is set for all the light it gets: the exposure reference rises
    # with the ambient light, which then costs fringe contrast per code, not saturation
    if ctx.get("units") == "signal":
        ctx["full_scale"] = ctx["full_scale"] + extra
    return frame + extra


def _harmonic_amplitudes(v: Any) -> bool:
    return (
        isinstance(v, Sequence)
        and len(v) <= 8
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 <= x <= 10 for x in v)
    )


def _angles(v: Any) -> bool:
    return (
        isinstance(v, Sequence)
        and len(v) <= 8
        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)
    )


def flicker_gain(
    rows: int,
    *,
    mains_hz: float,
    depth: float,
    harmonics: Sequence[float],
    harmonic_phases_deg: Sequence[float],
    line_time_us: float,
    exposure_us: float,
    start_s: float,
    phase_deg: float,
) -> FloatArray:
    """Each row's gain under a light ``1 + depth * sum_k h_k sin(2 pi k f t + phi_k)`` that
    flickers at ``f = 2 mains_hz`` (``h_1 = 1``, ``phi_1 = phase_deg``, ``h_k`` for k >= 2 the
    ``harmonics``): row ``y`` of a rolling shutter integrates the light over
    ``[t_y, t_y + T]`` with ``t_y = start_s + y * line_time`` and ``T`` the exposure, which
    scales harmonic k by ``sinc(k f T)`` and delays it by half the exposure. An exposure of a
    whole number of flicker periods gives every row the same light."""
    f = 2.0 * mains_hz
    t = start_s + np.arange(rows) * (line_time_us * 1e-6) + 0.5 * exposure_us * 1e-6
    gain = np.ones(rows)
    amps = [1.0, *harmonics]
    phases = [phase_deg, *harmonic_phases_deg, *([0.0] * len(harmonics))]
    for k, (h, phi) in enumerate(zip(amps, phases, strict=False), start=1):
        if h:
            gain += (
                depth
                * h
                * np.sinc(k * f * exposure_us * 1e-6)
                * np.sin(2 * np.pi * k * f * t + math.radians(phi))
            )
    return gain


@_effect(
    "flicker",
    stage="frame",
    doc="a lamp on the mains seen through a rolling shutter: the light `1 + depth sum_k h_k "
    "sin(2 pi k f t + phi_k)` at f = 2 `mains_hz` (h_1 = 1, phi_1 = `phase_deg`; `harmonics` "
    "[h_2, h_3, ...] at `harmonic_phases_deg`), row y exposed from `line_time_us` y for "
    "`exposure_us` (0: an instant; whole flicker periods average it out); frame i starts at "
    "i / `frame_rate_hz`. The light lights the fringes and the ambient alike, so list it after "
    "ambient_light and before the sensor's noise; the exposure reference rises to the brightest row",
    depth=Param(float, check=lambda v: math.isfinite(v) and 0 <= v <= 1, rule="in [0, 1]"),
    mains_hz=Param(
        float, default=50.0, check=lambda v: math.isfinite(v) and 1 <= v <= 1000, rule="in [1, 1000] Hz"
    ),
    harmonics=Param(
        list, default=[], check=_harmonic_amplitudes, rule="a list of at most 8 numbers in [0, 10]"
    ),
    harmonic_phases_deg=Param(list, default=[], check=_angles, rule="a list of at most 8 finite numbers"),
    line_time_us=Param(float, default=10.0, check=_pos, rule="a positive number"),
    exposure_us=Param(float, default=0.0, check=_nonneg, rule="a number >= 0"),
    phase_deg=Param(float, default=0.0, check=math.isfinite, rule="a finite number"),
    frame_rate_hz=Param(float, default=30.0, check=_pos, rule="a positive number"),
)
def flicker(
    frame: FloatArray,
    rng: np.random.Generator,
    ctx: dict[str, Any],
    *,
    depth: float,
    mains_hz: float = 50.0,
    harmonics: Sequence[float] = (),
    harmonic_phases_deg: Sequence[float] = (),
    line_time_us: float = 10.0,
    exposure_us: float = 0.0,
    phase_deg: float = 0.0,
    frame_rate_hz: float = 30.0,
) -> FloatArray:
    gain = flicker_gain(
        frame.shape[0],
        mains_hz=mains_hz,
        depth=depth,
        harmonics=harmonics,
        harmonic_phases_deg=harmonic_phases_deg,
        line_time_us=line_time_us,
        exposure_us=exposure_us,
        start_s=int(ctx.get("frame_index", 0)) / frame_rate_hz,
        phase_deg=phase_deg,
    )
    if ctx.get("units") == "signal":
        # the exposure is set for the brightest band, as a metering camera sets it
        ctx["full_scale"] = ctx["full_scale"] * float(np.max(gain))
    ctx["row_gain"] = gain
    return frame * gain[:, None]


@_effect(
    "exposure_drift",
    stage="frame",
    doc="frame-to-frame gain drift: a log-normal random walk of `sigma` per frame (seeded by the scene)",
    sigma=Param(float, check=_nonneg, rule="a number >= 0"),
)
def exposure_drift(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, sigma: float
) -> FloatArray:
    index = int(ctx.get("frame_index", 0))
    steps = np.random.default_rng(ctx.get("drift_seed", 0)).standard_normal(index + 1)
    return frame * math.exp(sigma * float(np.sum(steps[1:])) + sigma * float(steps[0]))


#: The rate a frame's time is reckoned at (frame i at i / rate) where the frame context
#: names no ``fps``: the flicker effect's default rate.
DEFAULT_FRAME_RATE_HZ = 30.0
#: Most steps of one light schedule.
MAX_SCHEDULE_STEPS = 4096


def _schedule(v: Any) -> bool:
    """Whether ``v`` is a light schedule. A malformed step raises :class:`ValueError` naming
    the step, so that the error of a long schedule points at the entry instead of repeating
    the whole list (``validate_effect`` lets it through)."""
    if not (isinstance(v, Sequence) and not isinstance(v, str) and 0 < len(v) <= MAX_SCHEDULE_STEPS):
        return False
    before: float | None = None
    for i, step in enumerate(v):
        what = f"effect 'light_schedule' parameter 'levels' step {i} ({step!r})"
        if not (
            isinstance(step, Sequence)
            and not isinstance(step, str)
            and len(step) == 2
            and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in step
            )
        ):
            raise ValueError(f"{what} must be a pair [t_s, level] of finite numbers")
        t, level = float(step[0]), float(step[1])
        if t < 0:
            raise ValueError(f"{what}: its time must be >= 0 s")
        if before is not None and t <= before:
            raise ValueError(f"{what}: times must increase strictly (the step before is at {before} s)")
        if not level > 0:
            raise ValueError(f"{what}: its level must be positive")
        before = t
    return True


def light_level(levels: Sequence[Sequence[float]], time_s: float) -> float:
    """The level of a stepwise light schedule at ``time_s``: that of the last step at or
    before it; 1 (the scene's nominal light) before the first step."""
    k = int(np.searchsorted([float(step[0]) for step in levels], time_s, side="right"))
    return float(levels[k - 1][1]) if k else 1.0


@_effect(
    "light_schedule",
    stage="frame",
    doc="the scene's light stepping over time: `levels` [[t_s, level], ...], each level (relative "
    "to the scene's nominal light) holding from its time until the next step's, 1 before the "
    "first; frame i is at i / the scene's fps (the sim driver: its stream's time). The exposure "
    "reference stays where it was, as a camera's fixed exposure does: list it before the "
    "sensor's noise",
    levels=Param(
        list,
        check=_schedule,
        rule=f"a list of 1 to {MAX_SCHEDULE_STEPS} pairs [t_s, level] (times >= 0, strictly increasing; levels > 0)",
    ),
)
def light_schedule(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, levels: Sequence[Sequence[float]]
) -> FloatArray:
    if "time_s" in ctx:
        t = float(ctx["time_s"])
    else:
        t = int(ctx.get("frame_index", 0)) / float(ctx.get("fps") or DEFAULT_FRAME_RATE_HZ)
    return frame * light_level(levels, t)


@_effect(
    "shot_noise",
    stage="frame",
    doc="Poisson photon noise with `photons` at full scale (the clean frame's maximum)",
    photons=Param(float, check=_pos, rule="a positive number"),
)
def shot_noise(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, photons: float
) -> FloatArray:
    full = ctx["full_scale"]
    if not full > 0:
        return frame
    lam = np.clip(frame, 0.0, None) * (photons / full)
    return rng.poisson(lam).astype(np.float64) * (full / photons)


@_effect(
    "read_noise",
    stage="frame",
    doc="Gaussian read noise of `electrons` rms, with `full_well_electrons` at full scale",
    electrons=Param(float, check=_nonneg, rule="a number >= 0"),
    full_well_electrons=Param(float, default=15000.0, check=_pos, rule="a positive number"),
)
def read_noise(
    frame: FloatArray,
    rng: np.random.Generator,
    ctx: dict[str, Any],
    *,
    electrons: float,
    full_well_electrons: float = 15000.0,
) -> FloatArray:
    sigma = electrons / full_well_electrons * ctx["full_scale"]
    return frame + rng.normal(0.0, sigma, frame.shape) if sigma > 0 else frame


@_effect(
    "gaussian_noise",
    stage="frame",
    doc="white Gaussian noise at `snr_db` against the fringe signal (the variance of the frame about its "
    "mean, a flicker's row gain divided out)",
    snr_db=Param(float, check=math.isfinite, rule="a finite number"),
)
def gaussian_noise(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, snr_db: float
) -> FloatArray:
    # the fringe signal is the scene's, not a lamp's bands across it (flicker keeps its gain)
    gain = ctx.get("row_gain")
    signal_var = float(np.var(frame if gain is None else frame / gain[:, None]))
    sigma = math.sqrt(signal_var / 10.0 ** (snr_db / 10.0)) if signal_var > 0 else 0.0
    return frame + rng.normal(0.0, sigma, frame.shape)


@_effect(
    "saturation",
    stage="frame",
    doc="the sensor clips at `level` times full scale (full well or ADC range)",
    level=Param(float, default=1.0, check=_pos, rule="a positive number"),
)
def saturation(
    frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, level: float = 1.0
) -> FloatArray:
    top = level * ctx["full_scale"] if ctx["units"] == "signal" else level * ctx["adu_max"]
    return np.minimum(frame, top)


@_effect(
    "quantize",
    stage="frame",
    doc="ADC: full scale maps to `exposure` of the code range of `bits` bits; rounded and "
    "clipped; `alignment` msb puts the code in the top bits of a 16-bit container",
    bits=Param(int, check=lambda v: 1 <= v <= 16, rule="an integer in 1..16"),
    exposure=Param(float, default=0.9, check=_unit, rule="in (0, 1]"),
    alignment=Param(str, default="lsb", check=lambda v: v in ("lsb", "msb"), rule="'lsb' or 'msb'"),
)
def quantize(
    frame: FloatArray,
    rng: np.random.Generator,
    ctx: dict[str, Any],
    *,
    bits: int,
    exposure: float = 0.9,
    alignment: str = "lsb",
) -> FloatArray:
    top = float(2**bits - 1)
    full = ctx["full_scale"]
    scale = exposure * top / full if full > 0 else 0.0
    codes = np.clip(np.rint(frame * scale), 0.0, top)
    shift = float(2 ** (16 - bits)) if alignment == "msb" else 1.0
    ctx.update(units="adu", adu_max=top * shift, adu_step=shift)
    return codes * shift


@_effect(
    "black_level",
    stage="frame",
    doc="the sensor's black-level offset of `adu` codes (after quantize), clipped to the code range",
    adu=Param(int, check=lambda v: 0 <= v <= 65535, rule="an integer in 0..65535"),
)
def black_level(frame: FloatArray, rng: np.random.Generator, ctx: dict[str, Any], *, adu: int) -> FloatArray:
    return np.minimum(frame + adu * ctx["adu_step"], ctx["adu_max"])


# -- validation and application ------------------------------------------------------------
def validate_effect(effect: Any) -> None:
    """Raise ``ValueError`` naming the effect and parameter that is wrong."""
    if not isinstance(effect, Mapping) or "name" not in effect:
        raise ValueError(f"an effect must be an object with a 'name', got {effect!r}")
    name = effect["name"]
    if name not in EFFECTS:
        raise ValueError(f"unknown effect {name!r}; known: {', '.join(sorted(EFFECTS))}")
    spec = EFFECTS[name]
    unknown = sorted(set(effect) - {"name"} - set(spec.params))
    if unknown:
        raise ValueError(f"effect {name!r} has unknown parameters: {', '.join(unknown)}")
    if spec.one_of:
        named = [p for p in spec.one_of if p in effect]
        if len(named) != 1:
            which = " or ".join(repr(p) for p in spec.one_of)
            verb = "needs parameter" if not named else "takes one parameter of"
            raise ValueError(f"effect {name!r} {verb} {which}, got {len(named)}")
    for pname, param in spec.params.items():
        if pname not in effect:
            if param.default is None:
                raise ValueError(f"effect {name!r} needs parameter {pname!r}")
            continue
        value = effect[pname]
        ok_type = isinstance(value, param.kind) or (param.kind is float and isinstance(value, int))
        if param.kind is list:
            ok_type = isinstance(value, (list, tuple))
        try:
            ok = not isinstance(value, bool) and ok_type and bool(param.check(value))
        except TypeError:
            ok = False
        if not ok:
            raise ValueError(f"effect {name!r} parameter {pname!r} must be {param.rule}, got {value!r}")


#: Effects of the sensor and its ADC: a change of the light (``flicker``) comes before them.
SENSOR_EFFECTS = frozenset(
    {"shot_noise", "read_noise", "gaussian_noise", "saturation", "quantize", "black_level"}
)


def validate_effects(effects: Sequence[Any]) -> None:
    """Each effect valid, each named at most once, ADU effects after ``quantize``."""
    seen: set[str] = set()
    for effect in effects:
        validate_effect(effect)
        name = effect["name"]
        if name in seen:
            raise ValueError(f"effect {name!r} is listed twice")
        if name == "black_level" and "quantize" not in seen:
            raise ValueError("effect 'black_level' is in ADU and must come after 'quantize'")
        if name == "flicker":
            after = sorted(seen & SENSOR_EFFECTS)
            if after:
                raise ValueError(
                    f"effect 'flicker' modulates the light and must come before {', '.join(after)}"
                )
            amplitude = effect["depth"] * (1.0 + sum(effect.get("harmonics", [])))
            if amplitude > 1.0:
                raise ValueError(
                    f"effect 'flicker' parameters 'depth' and 'harmonics' make the light negative "
                    f"(depth x (1 + sum of harmonics) = {amplitude:.3g} > 1)"
                )
            if len(effect.get("harmonic_phases_deg", [])) > len(effect.get("harmonics", [])):
                raise ValueError(
                    "effect 'flicker' parameter 'harmonic_phases_deg' is longer than 'harmonics'"
                )
        if {name} | seen >= {"screen", "display_pixels"}:
            raise ValueError(
                "effects 'screen' and 'display_pixels' both set the display's pixel grid: "
                "give the grid as 'screen' parameters 'pitch_mm' and 'fill'"
            )
        if name == "screen":
            params = EFFECTS["screen"].params
            black = sum(effect.get(k, params[k].default) for k in ("black_level", "black_rise"))
            if black >= 1.0:
                raise ValueError(
                    f"effect 'screen' parameters 'black_level' and 'black_rise' make black as "
                    f"bright as white off-axis (black_level + black_rise = {black:.3g} >= 1)"
                )
        seen.add(name)


def _params(effect: Mapping[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in effect.items() if k != "name"}


def optics_config(effects: Sequence[Mapping[str, Any]]) -> OpticsConfig:
    cfg = OpticsConfig()
    for effect in effects:
        spec = EFFECTS[effect["name"]]
        if spec.stage == "optics":
            spec.fn(cfg, **_params(effect))
    return cfg


def object_config(effects: Sequence[Mapping[str, Any]]) -> ObjectConfig:
    cfg = ObjectConfig()
    for effect in effects:
        spec = EFFECTS[effect["name"]]
        if spec.stage == "object":
            spec.fn(cfg, **_params(effect))
    return cfg


def apply_frame_effects(
    frame: FloatArray, effects: Sequence[Mapping[str, Any]], *, rng: np.random.Generator, ctx: dict[str, Any]
) -> FloatArray:
    """Apply the frame-stage effects in order; ``ctx`` needs ``camera``, ``mask_distance_mm``
    and ``mask_offset_mm``; ``full_scale`` defaults to the frame's maximum."""
    ctx.setdefault("full_scale", float(np.max(frame)) if frame.size else 0.0)
    ctx.setdefault("units", "signal")
    for effect in effects:
        spec = EFFECTS[effect["name"]]
        if spec.stage == "frame":
            frame = spec.fn(frame, rng, ctx, **_params(effect))
    return frame
