"""The exposure controller: metering of a raw frame and a pure control loop over exposure
time, analogue gain and frame accumulation.

Why not the mean: a lensless frame is the mask's shadow spread over the whole sensor, and
the code's information is in the fringes' contrast, which needs as many photons as the
sensor holds without clipping (a clipped fringe is lost information, not a brighter one).
So the loop meters a high percentile of the raw counts (:data:`DEFAULT_PERCENTILE`) and
aims it at a fraction of full scale (:attr:`ExposureConfig.target`) that leaves headroom for
noise and for the brightest few pixels; the clipped share and the mean are reported beside
it.

Model: the counts above the black level scale linearly with ``exposure x gain`` (gain in
dB, ``10^(dB/20)`` linear), so one unclipped frame says how much brighter or darker the
next should be, and the loop steps there at once instead of creeping. A clipped frame
hides its true level: the loop then estimates it from a lower percentile that did not
clip, scaled by the shape (each percentile over the high one) of the last unclipped frame,
which light scaling does not change; with no such percentile or no shape yet it steps down
hard, by 4 to 8 (more the larger the clipped share), and by a further 8 for each such step
in a row that was not enough.

Order of the controls (brightness ``B = exposure_us x 10^(gain_db/20)``):

1. exposure up to the cap ``min(max_exposure_us, camera maximum)`` (motion blur sets it);
   under flicker (mains known, or detected by the caller) whole flicker periods
   (``1 / (2 mains)``: 10 ms at 50 Hz, 8.333 ms at 60 Hz), which every row of a rolling
   shutter integrates to the same light, when the cap holds at least one; below one
   period, or with a cap under a period, a free exposure (the pipeline removes the
   flicker's bands then);
2. analogue gain, from the camera's minimum up to ``min(max_gain_db, camera maximum)``
   (it also makes up what rounding down to whole periods lost: at most ``(n+1)/n``);
3. frame accumulation (1, 2, 4, 8), once exposure is at its cap: gain brings the level
   to the target but not the photons, so a frame exposed at the cap that needs a brightness
   ``D`` times the cap's at the minimum gain (the gain in use, linear, times what the
   maximum gain still leaves short) holds ``D`` times fewer photons than a well-exposed
   one and needs about ``D`` frames averaged to reach its shot-noise SNR (a still code;
   the worker's motion test restarts it). It doubles above ``N (1 + band)`` and halves
   below ``N/2 (1 - band)``.

Every request is clamped to the camera's :class:`~fzascan.drivers.base.ControlLimits`; a
control that is not writable is never asked for (it stays at the value frames report).

Stability: a change is made only when the level leaves a dead band ``target x (1 +- band)``
or the frame clipped, and aims at the target's centre (hysteresis: the next frame lands
near the centre, far from the band's edges). A correction within a factor
:attr:`ExposureConfig.large_step` waits until :attr:`ExposureConfig.hold_frames` frames
have passed since the last change (noise cannot make it change every frame); a larger one,
a clipped frame, or the correction that finishes a large step is made on the first frame
exposed with the current controls.
A request equal to the controls in force is not made.

Frames the loop is moving away from: while a request is pending (the frame was exposed
with controls the loop is replacing, or made it ask), a frame whose shadow clipped or whose
level is off the target by more than :attr:`ExposureConfig.skip_factor` is wrong by what
the loop already knows; :meth:`ExposureController.unusable` says so (``clipped``,
``off-band``), and the worker skips it (counted by reason, ``fzascan_frames_skipped_total``)
instead of searching it for a code: the next frames, exposed with the new controls, come
within a frame or two.

Latency: a change takes effect on the first frame exposed after it. The loop keeps the
request pending and ignores every frame until one reports (``Frame.exposure_us``,
``Frame.gain_db``) the requested values and at least :attr:`ExposureConfig.latency_frames`
frames have passed (drivers that stamp a frame with the last value set, rather than the
value the sensor used, are covered by that count). A camera that keeps reporting other
values for :attr:`ExposureConfig.max_latency_frames` frames is taken to have changed the
request: the loop carries on from what frames report, does not ask the same again, and,
unless the difference is a rounding (line time, gain steps), shows an error naming the
control.

Interface (all pure but :func:`limits_of`, which asks a driver):

- :func:`meter` ``(pixels, full_scale, *, black_level, percentile, ...) -> FrameStats``:
  the raw frame's statistics from a strided subsample (cheap, no full sort);
  :func:`full_scale_of` ``(pixel_format)`` gives ``full_scale``.
- :class:`ExposureConfig` (from settings: ``Settings.exposure_config()``),
  :class:`CameraLimits` (``limits_of(driver)``), :class:`ExposureController`
  ``(config, limits)``.
- ``controller.initial(current) -> ExposureState``;
  ``controller.update(state, stats, exposed, *, flicker_hz) -> (state, Controls | None)``
  once per frame, ``exposed`` from :func:`exposed_controls` ``(frame, state)``;
  ``controller.refused(state, *, control, value, reason) -> state`` when the camera
  refused a value; ``state.to_dict()`` for ``/health`` and ``/metrics``.
- :func:`effective_mode` ``(mode, supported_controls)``: ``manual`` for a source that
  cannot be re-exposed (a replay, the simulator).
- :class:`ExposureLoop`: the controller on the capture thread; each call returns a
  :class:`FrameLight`, the loop's word on that frame for the worker (why it is unusable,
  if it is, and the accumulation in force).

A capture loop::

    controller = ExposureController(settings.exposure_config(), limits_of(driver))
    state = controller.initial(Controls(driver.get_control("exposure_us"), gain, 1))
    for each frame:
        stats = meter(frame.pixels, full_scale_of(frame.pixel_format))
        state, request = controller.update(state, stats, exposed_controls(frame, state),
                                           flicker_hz=detected_or_None)
        if request is not None:
            for name in state.changed:  # the fields of request that differ from now
                value = getattr(request, name)
                if name == "accumulate_frames": worker accumulation = value
                else:
                    try: driver.set_control(name, value)
                    except DriverError as exc:
                        state = controller.refused(state, control=name, value=value,
                                                   reason=str(exc))
                        break

Modes (``FZASCAN_EXPOSURE``): ``auto`` runs this loop; ``manual`` never touches the camera;
``camera`` leaves exposure to the camera's own ExposureAuto/GainAuto. In the last two the
loop still meters and reports (state ``off``) and never requests anything.
"""

from __future__ import annotations

import dataclasses
import math
import threading
from collections.abc import Callable, Collection
from typing import Any, Literal, get_args

import numpy as np
import numpy.typing as npt

from fzascan.drivers.base import ControlLimits, DriverError, Frame
from fzascan.drivers.formats import BAYER, BITS, canonical

ExposureMode = Literal["auto", "manual", "camera"]
EXPOSURE_MODES: tuple[str, ...] = get_args(ExposureMode)
#: The loop's condition: ``off`` in the modes that do not control (manual, camera).
LoopStatus = Literal["settling", "settled", "limited", "error", "off"]

#: The exposure cap's default and bounds, microseconds: a code moving a few cm/s blurs
#: fringes finer than a few sensor pixels beyond a few ms; the bounds keep a cap within what
#: a sensor does (tens of us) and what a hand-held code survives (a tenth of a second).
DEFAULT_EXPOSURE_MAX_US = 4000.0
EXPOSURE_MAX_US_MIN = 10.0
EXPOSURE_MAX_US_MAX = 100_000.0
MAINS_HZ: tuple[int, ...] = (50, 60)

#: The percentile metered, and the lower ones kept to estimate it from when it clips.
DEFAULT_PERCENTILE = 99.9
QUANTILES: tuple[float, ...] = (0.1, 1.0, 10.0, 25.0, 50.0, 75.0, 90.0, 99.0)
#: Samples of the strided subsample: the 99.9th percentile rests on tens of pixels.
DEFAULT_MAX_SAMPLES = 1 << 16


def check_exposure_mode(value: object) -> ExposureMode:
    """``value`` as an :data:`ExposureMode` (``ValueError`` naming the choices otherwise)."""
    text = value.strip().lower() if isinstance(value, str) else value
    if text == "auto":
        return "auto"
    if text == "manual":
        return "manual"
    if text == "camera":
        return "camera"
    raise ValueError(f"exposure mode must be one of {', '.join(EXPOSURE_MODES)}, got {value!r}")


def check_max_exposure_us(value: float) -> float:
    """The exposure cap, finite and within ``[EXPOSURE_MAX_US_MIN, EXPOSURE_MAX_US_MAX]``."""
    v = float(value)
    if not (math.isfinite(v) and EXPOSURE_MAX_US_MIN <= v <= EXPOSURE_MAX_US_MAX):
        raise ValueError(
            f"the exposure cap must be {EXPOSURE_MAX_US_MIN:g} to {EXPOSURE_MAX_US_MAX:g} us, got {value!r}"
        )
    return v


def parse_mains_hz(value: object) -> int | Literal["auto"]:
    """50, 60 or ``"auto"`` from a setting (text from the environment, or a number)."""
    if isinstance(value, str):
        text = value.strip().lower()
        if text == "auto":
            return "auto"
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"mains_hz must be 50, 60 or auto, got {text!r}") from None
    if isinstance(value, (int, float)) and not isinstance(value, bool) and value in MAINS_HZ:
        return int(value)
    raise ValueError(f"mains_hz must be 50, 60 or auto, got {value!r}")


def full_scale_of(pixel_format: str) -> int:
    """The largest count a frame of ``pixel_format`` holds: ``2^bits - 1``, four times
    that for a Bayer mosaic reduced to one plane by summing each 2 x 2 cell."""
    name = canonical(pixel_format)
    if name in BAYER:
        return 4 * ((1 << BAYER[name]) - 1)
    return (1 << BITS[name]) - 1


def effective_mode(mode: ExposureMode, supported_controls: Collection[str]) -> ExposureMode:
    """The mode that applies to a driver: ``manual`` where it cannot set ``exposure_us`` (a
    replay or recording was exposed when it was made; nothing can re-expose it)."""
    return mode if "exposure_us" in supported_controls else "manual"


# -- metering ------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FrameStats:
    """A raw frame's statistics, from a strided subsample of ``samples`` pixels.

    ``high`` is the ``percentile``-th percentile of the counts, ``quantiles`` the counts at
    :data:`QUANTILES` (ascending), ``clipped_fraction`` the share of samples at or above
    ``clip_threshold`` (full scale minus a margin: a sensor saturates a little below its
    nominal top count). An empty frame has ``samples == 0`` and zeros elsewhere; every
    number is finite.
    """

    samples: int
    full_scale: float
    black_level: float
    clip_threshold: float
    percentile: float
    high: float
    mean: float
    clipped_fraction: float
    quantiles: tuple[float, ...]

    @property
    def level(self) -> float:
        """The high percentile as a fraction of full scale."""
        return self.high / self.full_scale

    @property
    def clipped(self) -> bool:
        """The high percentile is unusable: it, or more than the share of pixels above it,
        sits at the clip threshold (the true level is unknown)."""
        if self.samples == 0:
            return False
        return self.high >= self.clip_threshold or self.clipped_fraction > 1.0 - self.percentile / 100.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "samples": self.samples,
            "level": round(self.level, 4),
            "high": round(self.high, 2),
            "mean": round(self.mean, 2),
            "clipped_fraction": round(self.clipped_fraction, 6),
        }


def _rank(q: float, n: int) -> int:
    return min(n - 1, max(0, round(q / 100.0 * (n - 1))))


def meter(
    pixels: npt.ArrayLike,
    full_scale: float,
    *,
    black_level: float = 0.0,
    percentile: float = DEFAULT_PERCENTILE,
    clip_margin: float = 0.01,
    max_samples: int = DEFAULT_MAX_SAMPLES,
) -> FrameStats:
    """The statistics the exposure loop needs of a raw frame (integer counts, before any
    binning, ``full_scale`` the largest count its format holds).

    A strided subsample (rows every ``s``, columns every ``s + 1``: steps that share no
    period with the fringes) of at most ``max_samples`` pixels, and one ``np.partition`` at
    the ranks of every percentile wanted, instead of a sort of the whole frame: the
    percentiles of a smooth shadow do not need every pixel, and the cost stays a small
    fraction of a frame period. Non-finite values (a float frame) count as 0 or full scale.
    """
    if not (math.isfinite(full_scale) and full_scale > 0):
        raise ValueError(f"full_scale must be a positive number, got {full_scale!r}")
    if not 50.0 < percentile < 100.0:
        raise ValueError(f"percentile must be within (50, 100), got {percentile!r}")
    if not 0.0 <= clip_margin < 0.5:
        raise ValueError(f"clip_margin must be within [0, 0.5), got {clip_margin!r}")
    black = float(black_level) if math.isfinite(black_level) else 0.0
    black = min(max(black, 0.0), 0.5 * full_scale)
    threshold = full_scale * (1.0 - clip_margin)
    a = np.asarray(pixels)
    if a.ndim != 2:
        a = a.reshape(1, -1) if a.ndim < 2 else a.reshape(a.shape[0], -1)
    if a.size == 0:
        return FrameStats(
            0, float(full_scale), black, threshold, percentile, 0.0, 0.0, 0.0, (0.0,) * len(QUANTILES)
        )
    step = max(1, math.ceil(math.sqrt(a.size / max(1, max_samples))))
    sub = a[::step, :: step + 1 if step > 1 else 1].ravel()
    if sub.dtype.kind == "f":
        sub = np.nan_to_num(sub, nan=0.0, posinf=float(full_scale), neginf=0.0)
    elif sub.dtype.kind not in "iu":
        sub = sub.astype(np.float64)
    n = sub.size
    high = float(np.partition(sub, _rank(percentile, n))[_rank(percentile, n)])
    # the lower percentiles only estimate a clipped frame's level: a quarter of the samples
    few = sub[::4] if n >= 4 * 1024 else sub
    m = few.size
    part = np.partition(few, sorted({_rank(q, m) for q in QUANTILES}))
    quantiles = tuple(float(part[_rank(q, m)]) for q in QUANTILES)
    clipped = int(np.count_nonzero(sub >= threshold)) / n
    mean = float(np.mean(sub, dtype=np.float64))
    return FrameStats(n, float(full_scale), black, threshold, percentile, high, mean, clipped, quantiles)


# -- controls, limits, configuration --------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Controls:
    """Exposure time (us), analogue gain (dB) and frames to average (the worker's
    accumulation, applied at once; the other two reach frames one latency later)."""

    exposure_us: float
    gain_db: float = 0.0
    accumulate_frames: int = 1

    @property
    def brightness(self) -> float:
        """``exposure_us x 10^(gain_db/20)``: what the counts above black scale with."""
        return self.exposure_us * 10.0 ** (self.gain_db / 20.0)

    def changes_from(self, other: Controls | None) -> dict[str, float | int]:
        """The fields that differ from ``other`` (all of them when ``other`` is None): what
        a caller sets."""
        out: dict[str, float | int] = {}
        if other is None or self.exposure_us != other.exposure_us:
            out["exposure_us"] = self.exposure_us
        if other is None or self.gain_db != other.gain_db:
            out["gain_db"] = self.gain_db
        if other is None or self.accumulate_frames != other.accumulate_frames:
            out["accumulate_frames"] = self.accumulate_frames
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "exposure_us": round(self.exposure_us, 3),
            "gain_db": round(self.gain_db, 3),
            "accumulate_frames": self.accumulate_frames,
        }


@dataclasses.dataclass(frozen=True)
class CameraLimits:
    """The camera's limits on the two sensor controls (unknown bounds: ``None``)."""

    exposure_us: ControlLimits = dataclasses.field(default_factory=ControlLimits)
    gain_db: ControlLimits = dataclasses.field(default_factory=ControlLimits)


def limits_of(driver: Any) -> CameraLimits:
    """The driver's limits on ``exposure_us`` and ``gain_db``; a control it does not
    support, or whose limits it cannot read, is not writable."""
    supported = driver.supported_controls()

    def one(name: str) -> ControlLimits:
        if name not in supported:
            return ControlLimits(writable=False)
        try:
            limits = driver.control_limits(name)
        except (DriverError, NotImplementedError):
            return ControlLimits(writable=False)
        return limits if isinstance(limits, ControlLimits) else ControlLimits(writable=False)

    return CameraLimits(exposure_us=one("exposure_us"), gain_db=one("gain_db"))


@dataclasses.dataclass(frozen=True)
class ExposureConfig:
    """What the loop aims at and how it moves (the defaults suit the DFM 37UX178).

    ``mains_hz`` None: the flicker frequency is whatever the caller detects. ``target``:
    the high percentile over full scale; ``dead_band``: the relative band around it left
    alone. ``large_step``: a correction beyond this factor is made at once, a smaller one
    after ``hold_frames`` frames. ``max_step_up``: the step from a frame with no signal.
    ``latency_frames``: frames after a request that cannot carry it yet;
    ``max_latency_frames``: after this many the camera is taken to have changed the
    request. ``exposure_tolerance`` (relative) or ``exposure_tolerance_us`` and
    ``gain_tolerance_db``: how close a frame's values must be to a request to carry it
    (cameras round to their line time and gain steps). ``skip_factor``: a frame off the
    target by more than this factor, or clipped, while the loop moves away from its
    controls, is not worth a scan (:meth:`ExposureController.unusable`).
    """

    mode: ExposureMode = "auto"
    max_exposure_us: float = DEFAULT_EXPOSURE_MAX_US
    mains_hz: int | None = None
    target: float = 0.82
    dead_band: float = 0.12
    large_step: float = 1.5
    hold_frames: int = 3
    max_gain_db: float = 24.0
    max_accumulate: int = 8
    skip_factor: float = 4.0
    max_step_up: float = 64.0
    latency_frames: int = 1
    max_latency_frames: int = 6
    exposure_tolerance: float = 0.03
    exposure_tolerance_us: float = 0.5
    gain_tolerance_db: float = 0.25

    def __post_init__(self) -> None:
        check_exposure_mode(self.mode)
        check_max_exposure_us(self.max_exposure_us)
        if self.mains_hz is not None and self.mains_hz not in MAINS_HZ:
            raise ValueError(f"mains_hz must be 50, 60 or None, got {self.mains_hz!r}")
        if not 0.1 <= self.target <= 0.95:
            raise ValueError(f"target must be within [0.1, 0.95] of full scale, got {self.target!r}")
        if not 0.01 <= self.dead_band <= 0.3 or self.target * (1 + self.dead_band) >= 0.99:
            raise ValueError(
                f"dead_band {self.dead_band!r} must be 0.01-0.3 and keep the band below full scale"
            )
        if not self.large_step > 1 + self.dead_band:
            raise ValueError("large_step must exceed 1 + dead_band")
        if self.hold_frames < 1 or self.latency_frames < 0 or self.max_latency_frames <= self.latency_frames:
            raise ValueError("need hold_frames >= 1 and 0 <= latency_frames < max_latency_frames")
        if self.max_accumulate < 1 or self.max_accumulate & (self.max_accumulate - 1):
            raise ValueError(f"max_accumulate must be a power of 2, got {self.max_accumulate!r}")
        if not (math.isfinite(self.max_gain_db) and math.isfinite(self.max_step_up) and self.max_step_up > 1):
            raise ValueError("max_gain_db must be finite and max_step_up above 1")
        if not (math.isfinite(self.skip_factor) and self.skip_factor >= self.large_step):
            raise ValueError(f"skip_factor must be at least large_step, got {self.skip_factor!r}")

    @property
    def fixed_flicker_hz(self) -> float | None:
        """The lamps' flicker when the mains frequency is set: twice it."""
        return None if self.mains_hz is None else 2.0 * self.mains_hz


# -- the loop's state ------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExposureState:
    """The loop between frames, and what ``/health`` and ``/metrics`` show of it.

    ``current``: the controls of the last frame metered (None before any is known);
    ``requested``: a change waiting for its first frame; ``frames_since_change``: frames
    since the last change; ``after_large``: that change was a large one (the correction
    after it is not held back: it only finishes the step); ``after_blind``: it was a blind
    one (from a clipped frame nothing could be estimated from), ``blind_steps`` how many
    of those in a row; ``profile``: each of :data:`QUANTILES` over the high percentile
    (above black) in the last unclipped frame; ``flicker_hz``: the flicker in force
    (latched from detection); ``refused``: a request the camera refused or did not carry
    out, not repeated; ``changed``: after a request, its fields that differ from the
    controls in force (what the caller sets), else empty; ``requests``: requests made.
    """

    mode: ExposureMode = "auto"
    status: LoopStatus = "settling"
    problem: str | None = None
    current: Controls | None = None
    requested: Controls | None = None
    frames_since_change: int = 1 << 30
    after_large: bool = False
    after_blind: bool = False
    blind_steps: int = 0
    level: float | None = None
    clipped_fraction: float | None = None
    profile: tuple[float, ...] | None = None
    flicker_hz: float | None = None
    refused: Controls | None = None
    frames: int = 0
    changed: tuple[str, ...] = ()
    requests: int = 0

    def to_dict(self) -> dict[str, Any]:
        c = self.current
        return {
            "mode": self.mode,
            "state": self.status,
            "problem": self.problem,
            "exposure_us": None if c is None else round(c.exposure_us, 3),
            "gain_db": None if c is None else round(c.gain_db, 3),
            "accumulate_frames": None if c is None else c.accumulate_frames,
            "level": None if self.level is None else round(self.level, 4),
            "clipped_fraction": None if self.clipped_fraction is None else round(self.clipped_fraction, 6),
            "flicker_hz": self.flicker_hz,
            "pending": self.requested is not None,
            "frames": self.frames,
            "requests": self.requests,
        }


def _finite_positive(v: float | None) -> bool:
    return v is not None and math.isfinite(v) and v > 0


def exposed_controls(frame: Frame, state: ExposureState) -> Controls | None:
    """The controls ``frame`` was exposed with, as far as it says: its exposure time
    (None when it carries none: the loop then counts frames), its gain or else the last one
    asked for or known, and the accumulation in force (the worker's own, immediate)."""
    if not (_finite_positive(frame.exposure_us) and frame.exposure_us is not None):
        return None
    known = state.requested or state.current
    gain = frame.gain_db
    if gain is None or not math.isfinite(gain):
        gain = known.gain_db if known is not None else 0.0
    accumulate = state.current.accumulate_frames if state.current is not None else 1
    return Controls(float(frame.exposure_us), float(gain), accumulate)


# -- the controller ----------------------------------------------------------------------------


def _lin(db: float) -> float:
    return 10.0 ** (db / 20.0)


def _db(linear: float) -> float:
    return 20.0 * math.log10(linear)


@dataclasses.dataclass(frozen=True)
class _Allocation:
    controls: Controls
    ratio: float  # achieved brightness over wanted (accumulation aside)
    reason: str | None  # the bound that keeps the level off target


@dataclasses.dataclass(frozen=True)
class ExposureController:
    """The pure loop: :meth:`update` once per frame; see the module docstring."""

    config: ExposureConfig = ExposureConfig()
    limits: CameraLimits = CameraLimits()

    def initial(self, current: Controls | None = None) -> ExposureState:
        """The state before the first frame; ``current``: the controls the camera has now
        (read from the driver), if known."""
        status: LoopStatus = "settling" if self.config.mode == "auto" else "off"
        return ExposureState(mode=self.config.mode, status=status, current=current)

    # -- public steps --------------------------------------------------------------------

    def update(
        self,
        state: ExposureState,
        stats: FrameStats,
        exposed: Controls | None,
        *,
        flicker_hz: float | None = None,
    ) -> tuple[ExposureState, Controls | None]:
        """One frame: ``stats`` of it, ``exposed`` the controls it was exposed with (None:
        the frame does not say), ``flicker_hz`` the flicker the caller detected in it (None:
        none seen). Returns the new state and the controls to apply, or None."""
        try:
            return self._update(state, stats, exposed=exposed, flicker_hz=flicker_hz)
        except Exception as exc:  # a defect must not stop capture: it shows as an error
            return dataclasses.replace(
                state, status="error", problem=f"exposure loop failed: {type(exc).__name__}: {exc}"
            ), None

    def refused(self, state: ExposureState, *, control: str, value: float, reason: str) -> ExposureState:
        """The camera refused ``control = value``: an error state naming both; the request
        is dropped (frames say what was applied) and not asked again."""
        problem = f"camera refused {control} = {value:g}" + (f": {reason}" if reason else "")
        refused = state.requested
        if refused is None and state.current is not None:
            if control == "exposure_us":
                refused = dataclasses.replace(state.current, exposure_us=float(value))
            elif control == "gain_db":
                refused = dataclasses.replace(state.current, gain_db=float(value))
        return dataclasses.replace(state, status="error", problem=problem, refused=refused, requested=None)

    def unusable(self, state: ExposureState, stats: FrameStats) -> str | None:
        """Why a frame, metered as ``stats`` and after which the loop is in ``state``, is not
        worth a scan: ``clipped`` (its shadow clipped) or ``off-band`` (its level off the
        target by more than :attr:`ExposureConfig.skip_factor`), while a request is pending
        (the loop is moving away from the controls it was exposed with); ``None``: scan it.
        A frame the loop cannot better (limited, or in the manual and camera modes) is
        always scanned."""
        if self.config.mode != "auto" or state.requested is None or stats.samples == 0:
            return None
        if stats.clipped:
            return "clipped"
        ratio, _ = self._wanted_ratio(stats, state.profile)
        factor = self.config.skip_factor
        return None if 1.0 / factor <= ratio <= factor else "off-band"

    # -- the loop --------------------------------------------------------------------------

    def _update(
        self, state: ExposureState, stats: FrameStats, *, exposed: Controls | None, flicker_hz: float | None
    ) -> tuple[ExposureState, Controls | None]:
        cfg = self.config
        s = dataclasses.replace(
            state,
            changed=(),
            mode=cfg.mode,
            frames=state.frames + 1,
            frames_since_change=min(state.frames_since_change + 1, 1 << 30),
            level=stats.level if stats.samples else None,
            clipped_fraction=stats.clipped_fraction if stats.samples else None,
        )
        if exposed is not None and not (
            _finite_positive(exposed.exposure_us) and math.isfinite(exposed.gain_db)
        ):
            exposed = None
        if cfg.mode != "auto":
            current = exposed if exposed is not None else s.current
            return dataclasses.replace(s, status="off", problem=None, current=current, requested=None), None

        # which controls this frame was exposed with; frames still carrying the old ones are skipped
        if s.requested is not None:
            req = s.requested
            early = s.frames_since_change <= cfg.latency_frames
            if exposed is None:
                if early:
                    return s, None
                exposed = req
            elif early or not self._carries(exposed, req):
                if s.frames_since_change < cfg.max_latency_frames:
                    return s, None
                # the camera rounded the request (line time, gain steps) or did not apply it
                s = dataclasses.replace(s, refused=req)
                if not self._close(exposed, req):
                    s = dataclasses.replace(s, status="error", problem=self._mismatch(req, exposed))
            elif s.status == "error" and s.refused != req:
                s = dataclasses.replace(s, status="settling", problem=None)
            exposed = dataclasses.replace(exposed, accumulate_frames=req.accumulate_frames)
            s = dataclasses.replace(s, requested=None, current=exposed)
        elif exposed is None:
            if s.current is None:
                return dataclasses.replace(
                    s, status="error", problem="frames carry no exposure time and none is known"
                ), None
            exposed = s.current
        else:
            acc = s.current.accumulate_frames if s.current is not None else exposed.accumulate_frames
            exposed = dataclasses.replace(exposed, accumulate_frames=acc)
            s = dataclasses.replace(s, current=exposed)
        if s.status == "error" and s.refused is None:
            # an error of the moment (a frame without exposure, a defect): gone with it
            s = dataclasses.replace(s, status="settling", problem=None)

        flicker = self._flicker(s.flicker_hz, flicker_hz, exposed)
        s = dataclasses.replace(s, flicker_hz=flicker)
        if stats.samples == 0:
            return s, None
        ratio, profile = self._wanted_ratio(stats, s.profile)
        if profile is not None:
            s = dataclasses.replace(s, profile=profile)
        blind = stats.clipped and ratio < 0
        if blind:
            # nothing to estimate from: hard, and harder each time in a row (8^k) that it
            # was not enough, so that a grossly overexposed start takes a few steps, not tens
            ratio = 1.0 / ((4.0 + 4.0 * min(1.0, stats.clipped_fraction)) * 8.0**s.blind_steps)
        s = dataclasses.replace(s, blind_steps=min(s.blind_steps + 1, 4) if blind else 0)

        band = cfg.dead_band
        in_band = 1.0 / (1.0 + band) <= ratio <= 1.0 / (1.0 - band)
        # a blind step lands anywhere in the band: the first frame after it is brought to the
        # centre (a measured step from there is exact), away from the edges noise crosses
        finishing = s.after_blind and not 1.0 / (1.0 + band / 3) <= ratio <= 1.0 / (1.0 - band / 3)
        large = stats.clipped or not (1.0 / cfg.large_step <= ratio <= cfg.large_step)
        if in_band and not finishing:
            canonical = self._allocate(exposed.brightness, exposed, flicker)
            if self._same(canonical.controls, exposed):
                return self._rest(s, None, in_band=True), None
        elif not (large or s.after_large or finishing) and s.frames_since_change < cfg.hold_frames:
            return s, None

        alloc = self._allocate(exposed.brightness * ratio, exposed, flicker)
        if self._same(alloc.controls, exposed):
            return self._rest(s, alloc.reason, in_band=in_band), None
        if s.refused is not None and self._same(alloc.controls, s.refused):
            # asked before and refused or not carried out: asking again would not help
            return self._rest(s, alloc.reason, in_band=in_band), None
        request = alloc.controls
        status: LoopStatus = "limited" if alloc.reason else "settling"
        problem = alloc.reason
        if s.status == "error":
            status, problem = "error", s.problem
        if self._sensor_same(request, exposed):
            # accumulation alone: the worker applies it at once, no frame to wait for
            request = dataclasses.replace(exposed, accumulate_frames=request.accumulate_frames)
            return dataclasses.replace(
                s,
                current=request,
                status=status,
                problem=problem,
                requests=s.requests + 1,
                changed=("accumulate_frames",),
                frames_since_change=0,
                after_large=large,
                after_blind=blind,
            ), request
        return dataclasses.replace(
            s,
            requested=request,
            status=status,
            problem=problem,
            requests=s.requests + 1,
            changed=tuple(request.changes_from(exposed)),
            frames_since_change=0,
            after_large=large,
            after_blind=blind,
        ), request

    def _rest(self, s: ExposureState, reason: str | None, *, in_band: bool) -> ExposureState:
        """No change needed or possible: settled (the level in band), or limited by
        ``reason`` or by the camera's resolution; a refusal's error stays until a later
        request is carried out."""
        if s.status == "error":
            return s
        if reason:
            return dataclasses.replace(s, status="limited", problem=reason)
        if not in_band:
            problem = "off target, and the controls in force are as near as the camera goes"
            return dataclasses.replace(s, status="limited", problem=problem)
        return dataclasses.replace(s, status="settled", problem=None)

    # -- the pieces --------------------------------------------------------------------------

    def _carries(self, exposed: Controls, request: Controls) -> bool:
        cfg = self.config
        de = abs(exposed.exposure_us - request.exposure_us)
        exposure_ok = de <= max(cfg.exposure_tolerance * request.exposure_us, cfg.exposure_tolerance_us)
        return exposure_ok and abs(exposed.gain_db - request.gain_db) <= cfg.gain_tolerance_db

    def _close(self, exposed: Controls, request: Controls) -> bool:
        """Near enough to be the camera's rounding of ``request`` (a fifth, 1 dB)."""
        ratio = exposed.exposure_us / request.exposure_us
        return 0.8 <= ratio <= 1.25 and abs(exposed.gain_db - request.gain_db) <= 1.0

    def _mismatch(self, request: Controls, exposed: Controls) -> str:
        frames = self.config.max_latency_frames
        parts = []
        if abs(exposed.exposure_us - request.exposure_us) > 0:
            parts.append(f"exposure_us {request.exposure_us:g} asked, {exposed.exposure_us:g} applied")
        if abs(exposed.gain_db - request.gain_db) > 0:
            parts.append(f"gain_db {request.gain_db:g} asked, {exposed.gain_db:g} applied")
        return f"camera did not apply the request after {frames} frames: " + "; ".join(parts)

    def _same(self, a: Controls, b: Controls) -> bool:
        """No change worth asking from ``b`` to ``a``."""
        return a.accumulate_frames == b.accumulate_frames and self._sensor_same(a, b)

    def _sensor_same(self, a: Controls, b: Controls) -> bool:
        """No exposure or gain change worth asking from ``b`` to ``a`` (relative steps
        only: at a short exposure a few microseconds are a large step)."""
        de = abs(a.exposure_us - b.exposure_us)
        return (
            de <= self.config.exposure_tolerance * b.exposure_us
            and abs(a.gain_db - b.gain_db) <= self.config.gain_tolerance_db
        )

    def _flicker(self, latched: float | None, detected: float | None, exposed: Controls) -> float | None:
        """The flicker frequency in force: the mains setting's, else the latest detected.
        A detection is kept while exposures are whole periods of it (they average the
        flicker away, so a detector cannot see it there); a frame exposed otherwise that
        shows none clears it."""
        fixed = self.config.fixed_flicker_hz
        if fixed is not None:
            return fixed
        if detected is not None and math.isfinite(detected) and 20.0 <= detected <= 1000.0:
            return float(detected)
        if latched is not None and _whole_periods(exposed.exposure_us, 1e6 / latched) == 0:
            return None
        return latched

    def _wanted_ratio(
        self, stats: FrameStats, profile: tuple[float, ...] | None
    ) -> tuple[float, tuple[float, ...] | None]:
        """The factor on brightness that brings the high percentile to the target (-1 for a
        clipped frame it cannot be estimated from), and the frame's profile when it is a
        usable (unclipped, lit) one."""
        cfg = self.config
        black = stats.black_level
        span = stats.full_scale - black
        goal = cfg.target * stats.full_scale - black
        if not stats.clipped:
            signal = stats.high - black
            if signal < max(1.0, 1e-3 * span):
                return cfg.max_step_up, None
            new_profile = None
            if signal >= 0.05 * span:
                new_profile = tuple(max(0.0, (v - black) / signal) for v in stats.quantiles)
            return min(cfg.max_step_up, goal / signal), new_profile
        # clipped: the true level is at least the clip threshold
        floor_signal = stats.clip_threshold - black
        estimate = 0.0
        if profile is not None:
            for v, p in zip(reversed(stats.quantiles), reversed(profile), strict=True):
                if v < stats.clip_threshold and p >= 0.05 and v - black >= 0.01 * span:
                    estimate = (v - black) / p
                    break
        if estimate >= 0.8 * floor_signal:  # lower: the scene changed shape, the profile is stale
            return goal / max(estimate, floor_signal), None
        return -1.0, None  # no estimate: the caller steps down blind

    def _ranges(self, exposed: Controls) -> tuple[float, float, float, float]:
        cfg, lim = self.config, self.limits
        if lim.exposure_us.writable:
            minimum = lim.exposure_us.minimum
            e_lo = float(minimum) if minimum is not None and _finite_positive(minimum) else 1.0
            e_hi = cfg.max_exposure_us
            if lim.exposure_us.maximum is not None and math.isfinite(lim.exposure_us.maximum):
                e_hi = min(e_hi, lim.exposure_us.maximum)
            e_hi = max(e_hi, e_lo)
        else:
            e_lo = e_hi = exposed.exposure_us
        if lim.gain_db.writable:
            g_lo = lim.gain_db.minimum if lim.gain_db.minimum is not None else 0.0
            g_lo = g_lo if math.isfinite(g_lo) else 0.0
            g_hi = cfg.max_gain_db
            if lim.gain_db.maximum is not None and math.isfinite(lim.gain_db.maximum):
                g_hi = min(g_hi, lim.gain_db.maximum)
            g_hi = max(g_hi, g_lo)
        else:
            g_lo = g_hi = exposed.gain_db
        return e_lo, e_hi, g_lo, g_hi

    def _allocate(self, brightness: float, exposed: Controls, flicker_hz: float | None) -> _Allocation:
        """Controls for ``brightness`` in the order exposure (whole flicker periods where
        the cap holds one), gain, accumulation; clamped to the limits."""
        cfg = self.config
        e_lo, e_hi, g_lo, g_hi = self._ranges(exposed)
        period = 1e6 / flicker_hz if flicker_hz else None
        exposure = min(max(brightness / _lin(g_lo), e_lo), e_hi)
        if period is not None and self.limits.exposure_us.writable and e_hi >= period:
            n = _whole_periods(exposure, period, round_down=True)
            n = min(n, int(e_hi / period + 1e-9))
            if n >= 1 and n * period >= e_lo:
                exposure = n * period
        gain = min(max(_db(max(brightness, 1e-12) / exposure), g_lo), g_hi)
        if gain - g_lo < 1e-9:
            gain = g_lo
        achieved = exposure * _lin(gain)
        ratio = achieved / brightness
        # accumulation: the photons short of a well-exposed frame (the brightness wanted over
        # the longest exposure at the minimum gain: gain makes up the level, not the photons)
        e_top = e_hi
        if period is not None and self.limits.exposure_us.writable and e_hi >= period:
            e_top = int(e_hi / period + 1e-9) * period
        deficit = brightness / (e_top * _lin(g_lo))
        n_acc = min(max(1, exposed.accumulate_frames), cfg.max_accumulate)
        band = cfg.dead_band
        while n_acc < cfg.max_accumulate and deficit > n_acc * (1.0 + band):
            n_acc *= 2
        while n_acc > 1 and deficit < (n_acc / 2) * (1.0 - band):
            n_acc //= 2
        controls = Controls(exposure_us=exposure, gain_db=gain, accumulate_frames=n_acc)
        reason = None
        if ratio < 1.0 - band:
            reason = (
                f"too dark: exposure {exposure:.0f} us (cap {e_hi:.0f} us), gain {gain:.1f} dB "
                f"(maximum {g_hi:.1f} dB), accumulating {n_acc} of at most {cfg.max_accumulate} frames"
            )
        elif ratio > 1.0 + band:
            reason = (
                f"too bright: exposure {exposure:.0f} us (minimum {e_lo:.0f} us), "
                f"gain {gain:.1f} dB (minimum {g_lo:.1f} dB)"
            )
        return _Allocation(controls, ratio, reason)


def _whole_periods(exposure_us: float, period_us: float, *, round_down: bool = False) -> int:
    """How many whole flicker periods ``exposure_us`` is: rounded down within a few per cent
    when ``round_down`` (an allocation), else 0 unless it is a whole number of them."""
    k = exposure_us / period_us
    if round_down:
        return math.floor(k + 0.05)
    n = round(k)
    return n if n >= 1 and abs(k - n) <= 0.02 * n else 0


# -- the loop on a stream --------------------------------------------------------------------


class ExposureLoop:
    """The controller on a camera's stream: a frame hook of the worker's capture thread
    (:class:`fzascan.service.worker.capture.FrameHook`). Each raw frame, before binning and
    before the mailbox (so a frame the scans never see still counts for the latency), is
    metered, the controller updated, and what it asks written through the driver's
    ``set_control``; a value the camera refuses leaves the loop in its error state (shown on
    ``/health``), never an exception on the capture thread. Each call returns the frame's
    :class:`FrameLight`, which the capture thread hands on with the frame: the accumulation
    the loop asks for (the worker's still-scene accumulator averages at least that many
    frames, and at least ``FZASCAN_ACCUMULATE_FRAMES`` unless that is 1: off) and whether the
    frame is worth a scan (:meth:`ExposureController.unusable`). In the ``manual`` and
    ``camera`` modes the loop only meters (``/health`` shows the light all the same).

    ``snapshot()`` is what ``/health`` and ``/metrics`` read, from any thread."""

    def __init__(self, config: ExposureConfig, driver: Any) -> None:
        self._controller = ExposureController(config, limits_of(driver))
        self._lock = threading.Lock()
        self._state = self._controller.initial(_controls_now(driver))
        self._detected_hz: float | None = None

    @property
    def state(self) -> ExposureState:
        with self._lock:
            return self._state

    def snapshot(self) -> dict[str, Any]:
        return self.state.to_dict()

    def register_metrics(self, registry: Any) -> None:
        """Gauges of the loop read at scrape time: exposure, gain, level, clipped share."""
        from prometheus_client import Gauge

        def read(key: str) -> Callable[[], float]:
            def value() -> float:
                v = self.snapshot().get(key)
                return float("nan") if v is None else float(v)

            return value

        for name, key, doc in (
            ("fzascan_exposure_us", "exposure_us", "Exposure time of the last metered frame, microseconds"),
            ("fzascan_gain_db", "gain_db", "Analogue gain of the last metered frame, dB"),
            ("fzascan_exposure_level", "level", "High percentile of the last raw frame over full scale"),
            (
                "fzascan_clipped_fraction",
                "clipped_fraction",
                "Share of the last raw frame's pixels at full scale",
            ),
        ):
            Gauge(name, doc, registry=registry).set_function(read(key))

    def configure(self, config: ExposureConfig, driver: Any) -> None:
        """A new mode or cap, from the next frame on (``PUT /config``); the state carries
        over, so the loop goes on from the controls in force. The camera's own automatic
        exposure is switched on for ``camera`` and off otherwise, where it has one."""
        if "auto_exposure" in driver.supported_controls():
            driver.set_control("auto_exposure", "continuous" if config.mode == "camera" else "off")
        with self._lock:
            limits = self._controller.limits
            self._controller = ExposureController(config, limits)
            status: LoopStatus = "settling" if config.mode == "auto" else "off"
            self._state = dataclasses.replace(self._state, mode=config.mode, status=status, problem=None)

    def flicker_seen(self, mains_hz: float | None) -> None:
        """A scan found a lamp's bands of this mains frequency (``quality.flicker.mains_hz``:
        known where the camera's line time is): the next frame's update hears of it once,
        and the controller keeps it while its exposures average it out."""
        if mains_hz is not None and math.isfinite(mains_hz) and mains_hz > 0:
            with self._lock:
                self._detected_hz = 2.0 * float(mains_hz)

    def __call__(self, frame: Frame, driver: Any) -> FrameLight:
        with self._lock:
            state, controller = self._state, self._controller
            detected, self._detected_hz = self._detected_hz, None
        stats = meter(frame.pixels, full_scale_of(frame.pixel_format))
        flicker_hz = controller.config.fixed_flicker_hz or detected
        state, request = controller.update(
            state, stats, exposed_controls(frame, state), flicker_hz=flicker_hz
        )
        if request is not None:
            for name in state.changed:
                if name == "accumulate_frames":
                    continue
                value = getattr(request, name)
                try:
                    driver.set_control(name, value)
                except DriverError as exc:
                    state = controller.refused(state, control=name, value=value, reason=str(exc))
                    break
        with self._lock:
            if controller is self._controller:  # else a new configuration came in meanwhile
                self._state = state
        accumulate = state.current.accumulate_frames if state.current is not None else 1
        return FrameLight(
            sequence=frame.sequence,
            unusable=controller.unusable(state, stats),
            accumulate_frames=accumulate if controller.config.mode == "auto" else 1,
        )


@dataclasses.dataclass(frozen=True)
class FrameLight:
    """The exposure loop's word on one raw frame (:class:`ExposureLoop`), handed on with it
    to the worker: ``unusable``, why a scan of it would be wasted (``clipped``,
    ``off-band``: :meth:`ExposureController.unusable`; ``None``: scan it), and the
    accumulation the loop asks for from this frame on (1 outside the ``auto`` mode)."""

    sequence: int
    unusable: str | None = None
    accumulate_frames: int = 1


def _controls_now(driver: Any) -> Controls | None:
    """The exposure and gain the camera has now, where it says (None: unknown)."""
    try:
        exposure = float(driver.get_control("exposure_us"))
    except (DriverError, TypeError, ValueError):
        return None
    try:
        gain = float(driver.get_control("gain_db")) if "gain_db" in driver.supported_controls() else 0.0
    except (DriverError, TypeError, ValueError):
        gain = 0.0
    if not (_finite_positive(exposure) and math.isfinite(gain)):
        return None
    return Controls(exposure, gain)
