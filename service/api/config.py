"""``GET /config`` and ``PUT /config``: the live settings, and changing them while running.

The body is read here, not by FastAPI's body parsing, because a configuration change must be
refused with a clear 400 before it costs anything: at most 16 KiB, strict JSON (no NaN or
Infinity), bounded nesting (``service.live_config.parse_change``). It is then validated as a
:class:`~service.live_config.ConfigUpdate` (each key on its own) and merged into a
`LiveConfig` (the checks across keys and against the camera); on
any error nothing changes. A valid change replaces ``ctx.settings``, the one settings object
every route and token check reads, and the worker's options at once.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, HTTPException, Request
from pydantic import ValidationError

from fzascan.drivers.base import DriverError

from ..live_config import MAX_BODY_BYTES, ConfigError, ConfigUpdate, ConfigView, parse_change, validate_change
from ..settings import LIVE_SETTINGS, Settings, format_errors
from .deps import CtxDep, SettingsDep, read_bounded

router = APIRouter(tags=["config"])

#: settings that exist but only take effect at start (``port``, ``driver``, ...)
FIXED_SETTINGS = frozenset(Settings.model_fields) - frozenset(LIVE_SETTINGS)


def live_settings(settings: Settings) -> dict[str, Any]:
    return {k: getattr(settings, k) for k in LIVE_SETTINGS}


@router.get("/config", response_model=ConfigView)
async def get_config(settings: SettingsDep) -> dict[str, Any]:
    """The live settings in force."""
    return live_settings(settings)


@router.put(
    "/config",
    response_model=ConfigView,
    responses={400: {"description": "refused change; the running configuration is unchanged"}},
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": ConfigUpdate.model_json_schema()}},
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
        update = ConfigUpdate.model_validate(change)
        live = validate_change(live_settings(ctx.settings), update, ctx.camera.shape)
        new = ctx.settings.model_copy(update=live.model_dump())
        options = new.scan_options()
    except (ValidationError, ValueError) as exc:
        raise HTTPException(400, format_errors(exc)) from None
    if ctx.exposure is not None and (new.exposure, new.exposure_max_us) != (
        ctx.settings.exposure,
        ctx.settings.exposure_max_us,
    ):
        try:
            ctx.exposure.configure(new.exposure_config(), ctx.driver)
        except DriverError as exc:
            raise HTTPException(400, f"exposure: {exc}") from None
    ctx.worker.update_options(options, new.repeat_window_s, new.accumulate_frames, new.motion_threshold)
    ctx.settings = new
    return live_settings(new)
