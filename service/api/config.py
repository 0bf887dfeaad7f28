"""``GET /config`` and ``PUT /config``: the live settings, and changing them while running.

The body is read here, not by FastAPI's body parsing, because a configuration change must be
refused with a clear 400 before it costs anything: at most 16 KiB (413 past it), strict JSON
(no NaN or Infinity), bounded nesting (``service.live_config.parse_change``). It is then
validated as a :class:`~service.live_config.ConfigUpdate`, each key on its own and strictly
(a number is a JSON number, never a string holding one: what the documented schema says;
JSON has one number type, so ``56.0`` is the integer 56, as JSON Schema's ``integer`` has it),
400 when it is not one; and merged into a `LiveConfig`, the checks across keys and against
the camera, 409 when the keys, each valid, make no valid configuration together (no JSON
Schema can say that ``z_min_mm`` must stay below the ``z_max_mm`` in force). On any error
nothing changes. A valid change replaces ``ctx.settings``, the one settings object every route
and token check reads, and the worker's options at once.

The body's schema in ``/openapi.json`` (:func:`change_schema`) is every bound the server
checks on a key alone: no ``null`` (leave a key out to keep its value), the focus metrics
and decoders this installation has, the binning's range.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from pydantic import ValidationError

from fzascan.drivers.base import DriverError
from fzascan.pipeline.decode import DECODERS, zxing_available
from fzascan.pipeline.metrics import metric_names

from ..live_config import (
    MAX_BODY_BYTES,
    ConfigError,
    ConfigUpdate,
    ConfigView,
    LiveConfig,
    parse_change,
    validate_change,
)
from ..settings import LIVE_SETTINGS, Settings, format_errors
from .deps import CtxDep, SettingsDep, read_bounded, refusals

router = APIRouter(tags=["config"])

#: settings that exist but only take effect at start (``port``, ``driver``, ...)
FIXED_SETTINGS = frozenset(Settings.model_fields) - frozenset(LIVE_SETTINGS)


def live_settings(settings: Settings) -> dict[str, Any]:
    return {k: getattr(settings, k) for k in LIVE_SETTINGS}


def _json_number(v: Any) -> Any:
    """A JSON number without a fraction as the integer it is (JSON Schema's ``integer``)."""
    return int(v) if isinstance(v, float) and v.is_integer() else v


def change_schema() -> dict[str, Any]:
    """The JSON Schema of ``PUT /config``'s body: each key of :class:`ConfigUpdate` as the
    whole configuration bounds it (:class:`LiveConfig`; none required, none nullable), with
    what the validators check beyond a type: the metric's and the decoders' names, the
    binning's 1..16."""
    schema = LiveConfig.model_json_schema()
    schema.pop("required", None)
    schema["title"] = ConfigUpdate.__name__
    schema["description"] = ConfigUpdate.__doc__ and " ".join(ConfigUpdate.__doc__.split())
    props = schema["properties"]
    props["metric"] = {**props["metric"], "enum": metric_names()}
    decoders = [d for d in DECODERS if d != "zxing" or zxing_available()]
    props["decoders"] = {**props["decoders"], "items": {"type": "string", "enum": decoders}}
    props["binning"] = {
        **props["binning"],
        "anyOf": [{"type": "integer", "minimum": 1, "maximum": 16}, {"const": "auto", "type": "string"}],
    }
    return schema


@router.get("/config", response_model=ConfigView)
async def get_config(settings: SettingsDep) -> dict[str, Any]:
    """The live settings in force."""
    return live_settings(settings)


@router.put(
    "/config",
    response_model=ConfigView,
    responses=refusals(
        (400, "a body that is not a ConfigUpdate (not JSON, an unknown or fixed key, a value out of bounds)"),
        (
            409,
            "each key valid, but the configuration they make is not: z_min_mm not below z_max_mm, or "
            "a binning too coarse for this camera's frame",
        ),
        (413, f"a body of more than {MAX_BODY_BYTES} bytes"),
    ),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": change_schema()}},
        }
    },
)
async def put_config(request: Request, ctx: CtxDep) -> dict[str, Any]:
    """Change live settings (a :class:`ConfigUpdate`); on any error the running
    configuration stays as it was. Answers the configuration now in force."""
    try:
        change = parse_change(await read_bounded(request, MAX_BODY_BYTES))
    except ConfigError as exc:
        raise HTTPException(400, str(exc)) from None
    fixed = sorted(set(change) & FIXED_SETTINGS)
    if fixed:
        raise HTTPException(400, f"not changeable while running: {', '.join(fixed)}")
    try:
        update = ConfigUpdate.model_validate({k: _json_number(v) for k, v in change.items()}, strict=True)
    except ValidationError as exc:
        raise HTTPException(400, format_errors(exc)) from None
    try:
        live = validate_change(live_settings(ctx.settings), update, ctx.camera.shape)
        new = ctx.settings.model_copy(update=live.model_dump())
        options = new.scan_options()
    except (ValidationError, ValueError) as exc:
        raise HTTPException(409, format_errors(exc)) from None
    if ctx.exposure is not None and (new.exposure, new.exposure_max_us) != (
        ctx.settings.exposure,
        ctx.settings.exposure_max_us,
    ):
        try:
            ctx.exposure.configure(new.exposure_config(), ctx.driver)
        except DriverError as exc:
            raise HTTPException(409, f"exposure: {exc}") from None
    ctx.worker.update_options(
        options,
        repeat_window_s=new.repeat_window_s,
        accumulate_frames=new.accumulate_frames,
        motion_threshold=new.motion_threshold,
    )
    ctx.settings = new
    return live_settings(new)
