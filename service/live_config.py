"""``PUT /config``: what may change while the service runs, and within which bounds.

The environment's :class:`~service.settings.Settings` check types; a live change must also stay
within what the camera and the method handle, because a bad value reaches the running worker
at once. The bounds, and why:

- distances 10-2000 mm: the shadow's magnification ``1 + d/z`` must differ from 1 by more than
  the pixel pitch resolves (d is a few mm; at 2 m it is ~0.1 %), and nearer than 10 mm the
  paraxial model of the mask's shadow fails. The span also bounds the reference sweep's planes
  (``span / 5 mm`` <= 398), so no change can make a frame cost thousands of planes.
- ADMM 0-200 iterations, tau 0-10: the scan's tau is relative to the normalised signal (a
  fraction of it), and 200 iterations is ten times the default.
- binning 1-16, and at least 64 binned pixels a side of this camera's frame: past 16 the DFM
  frame is under 200 pixels a side, 8x already loses codes, and 16x turns paper-sim's 512
  pixels into 32.
- repeat window up to a day, accumulation 1-64 frames, motion threshold 1-100 (still ~1).
- exposure mode ``auto``, ``manual`` or ``camera``, and its cap within the bounds the
  environment's setting has (a cap bounds motion blur; past 0.1 s a moving code is a smear).

Every number must be finite (no NaN, no Infinity, which JSON cannot even read back), and an
unknown key is an error (``extra="forbid"``). A change is a :class:`ConfigUpdate` (each key
checked on its own), then the merged configuration a :class:`LiveConfig` (the checks across
keys). The old configuration stays in force on any error: nothing is assigned until the
whole change has been validated.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, field_validator, model_validator

from fzascan.pipeline.decode import check_decoders
from fzascan.pipeline.metrics import metric_names

from .exposure import EXPOSURE_MAX_US_MAX, EXPOSURE_MAX_US_MIN, ExposureMode

MAX_BODY_BYTES = 16 * 1024  # a configuration change is a few hundred bytes


class ConfigError(ValueError):
    """A refused configuration change (the message names the setting)."""


def _known_metric(v: str) -> str:
    if v not in metric_names():
        raise ValueError(f"unknown focus metric; known: {', '.join(metric_names())}")
    return v


def _known_decoders(v: list[str]) -> list[str]:
    return list(check_decoders(v))


def _binning_factor(v: int | str) -> int | str:
    if isinstance(v, int) and not 1 <= v <= 16:
        raise ValueError("binning must be 'auto' or 1..16")
    return v


# each live setting's type and bounds, once: the whole configuration and a change share them
DistanceMm = Annotated[float, Field(ge=10.0, le=2000.0)]
FocusStrategy = Literal["fast", "sweep"]
MetricName = Annotated[str, AfterValidator(_known_metric)]
AdmmIterations = Annotated[int, Field(ge=0, le=200)]
AdmmTau = Annotated[float, Field(ge=0.0, le=10.0)]
DecoderOrder = Annotated[list[str], Field(min_length=1, max_length=8), AfterValidator(_known_decoders)]
Binning = Annotated[int | Literal["auto"], AfterValidator(_binning_factor)]
RepeatWindowS = Annotated[float, Field(ge=0.0, le=86_400.0)]
AccumulateFrames = Annotated[int, Field(ge=1, le=64)]
MotionThreshold = Annotated[float, Field(gt=1.0, le=100.0)]
ExposureMaxUs = Annotated[float, Field(ge=EXPOSURE_MAX_US_MIN, le=EXPOSURE_MAX_US_MAX)]


class LiveConfig(BaseModel):
    """The settings ``PUT /config`` may change, with the bounds the module docstring gives:
    the whole configuration after a change."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    z_min_mm: DistanceMm
    z_max_mm: DistanceMm
    focus: FocusStrategy
    metric: MetricName
    admm_iterations: AdmmIterations
    admm_tau: AdmmTau
    decoders: DecoderOrder
    binning: Binning
    repeat_window_s: RepeatWindowS
    accumulate_frames: AccumulateFrames
    motion_threshold: MotionThreshold
    exposure: ExposureMode
    exposure_max_us: ExposureMaxUs

    @model_validator(mode="after")
    def _range(self) -> LiveConfig:
        if not self.z_min_mm < self.z_max_mm:
            raise ValueError("z_min_mm must be smaller than z_max_mm")
        return self


class ConfigView(BaseModel):
    """The live settings in force, as ``GET /config`` and ``PUT /config`` answer them. Plain
    types: the service may have started with values the environment's wider bounds allow."""

    z_min_mm: float
    z_max_mm: float
    focus: FocusStrategy
    metric: str
    admm_iterations: int
    admm_tau: float
    decoders: list[str]
    binning: int | Literal["auto"]
    repeat_window_s: float
    accumulate_frames: int
    motion_threshold: float
    exposure: ExposureMode
    exposure_max_us: float


class ConfigUpdate(BaseModel):
    """The body of ``PUT /config``: any of the live settings, each within its bounds; the
    ones left out keep their value. An unknown key, an explicit ``null`` or a non-finite
    number is refused."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    z_min_mm: DistanceMm | None = None
    z_max_mm: DistanceMm | None = None
    focus: FocusStrategy | None = None
    metric: MetricName | None = None
    admm_iterations: AdmmIterations | None = None
    admm_tau: AdmmTau | None = None
    decoders: DecoderOrder | None = None
    binning: Binning | None = None
    repeat_window_s: RepeatWindowS | None = None
    accumulate_frames: AccumulateFrames | None = None
    motion_threshold: MotionThreshold | None = None
    exposure: ExposureMode | None = None
    exposure_max_us: ExposureMaxUs | None = None

    @field_validator("*", mode="before")
    @classmethod
    def _not_null(cls, v: object) -> object:
        if v is None:
            raise ValueError("must not be null (leave the key out to keep the value)")
        return v

    def changes(self) -> dict[str, Any]:
        """The settings this update names, with their new values."""
        return self.model_dump(exclude_unset=True)


def _refuse_constant(name: str) -> Any:
    raise ConfigError(f"{name} is not a JSON number")


def parse_change(body: bytes) -> dict[str, Any]:
    """The JSON object in ``body``: UTF-8, strict JSON (no NaN/Infinity), bounded in size and
    depth (the size bounds the depth; a RecursionError is a refusal too)."""
    if len(body) > MAX_BODY_BYTES:
        raise ConfigError(f"a configuration change is at most {MAX_BODY_BYTES} bytes")
    try:
        text = body.decode("utf-8")
    except UnicodeDecodeError:
        raise ConfigError("the body must be UTF-8 JSON") from None
    try:
        change = json.loads(text, parse_constant=_refuse_constant)
    except RecursionError:
        raise ConfigError("the body is nested too deeply") from None
    except json.JSONDecodeError:
        raise ConfigError("the body must be a JSON object") from None
    if not isinstance(change, dict):
        raise ConfigError("the body must be a JSON object")
    return change


MIN_BINNED_SIDE = 64  # pixels: below this a QR module is under a pixel for any code the kiosk reads


def validate_change(
    current: dict[str, Any], update: ConfigUpdate, sensor_shape: tuple[int, int]
) -> LiveConfig:
    """The whole live configuration after ``update``; raises pydantic's ValidationError (the
    range z_min_mm < z_max_mm of the merged configuration), or ConfigError when the binning
    leaves fewer than :data:`MIN_BINNED_SIDE` pixels a side of this camera's frame."""
    live = LiveConfig.model_validate({**current, **update.changes()})
    if isinstance(live.binning, int) and min(sensor_shape) // live.binning < MIN_BINNED_SIDE:
        most = max(1, min(sensor_shape) // MIN_BINNED_SIDE)
        raise ConfigError(
            f"binning: at most {most} for this camera's {sensor_shape[1]} x {sensor_shape[0]} frame"
        )
    return live
