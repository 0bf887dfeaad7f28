"""``/health`` (public: a load balancer or systemd asks it without a token) and ``/metrics``
(Prometheus text, behind the token)."""

from __future__ import annotations

import time
from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..exposure import effective_mode
from ..schema import Health
from .deps import CtxDep

public = APIRouter(tags=["health"])
router = APIRouter(tags=["health"])


@public.get("/health", response_model=Health)
async def health(ctx: CtxDep) -> dict[str, Any]:
    """The worker's and the driver's state; ``status`` is ``starting``, ``ok``, ``degraded``
    (with ``problems``) or the worker's state when it is not running."""
    w = ctx.worker.state
    now = time.monotonic()
    stats = ctx.driver.stats.to_dict()
    ctx.metrics.dropped.set(w.frames_dropped)
    ctx.metrics.observe_driver(stats)
    problems = ctx.health.problems(ctx.worker, now)
    if ctx.exposure is not None:
        exposure = ctx.exposure.snapshot()
        if exposure["state"] == "error":
            problems.append(f"exposure: {exposure['problem']}")
    else:  # no loop: a source that cannot be re-exposed (a replay)
        exposure = {
            "mode": effective_mode(ctx.settings.exposure, ctx.driver.supported_controls()),
            "state": "off",
        }
    status = w.state
    if w.state == "running":
        status = "degraded" if problems else "ok" if ctx.uploads.ready else "starting"
    return {
        "status": status,
        "problems": problems,
        "driver": {"id": ctx.driver.camera_id, "gone": bool(ctx.driver.gone), **stats},
        "worker": {
            "state": w.state,
            "frames_captured": w.frames_captured,
            "frames_dropped": w.frames_dropped,
            "frames_scanned": w.frames_scanned,
            "scan_errors": w.scan_errors,
            "schema_errors": w.schema_errors,
            "journal_errors": w.journal_errors,
            "last_error": w.last_error,
            "lag_s": w.last_lag_s,
            "last_scan_ms": w.last_scan_ms,
            "paths": dict(w.paths),
            "refinements": w.refinements,
            "refinements_dropped": w.refinements_dropped,
            "since_last_result_s": None if w.last_result_s is None else now - w.last_result_s,
        },
        "exposure": exposure,
        "uploads": ctx.uploads.stats(),
        "retention": ctx.retention.stats(),
        "clients": len(ctx.broadcaster.subscribers),
        "client_overflows": ctx.broadcaster.overflows,
        # the publisher's own counter: the journal's lock is held through every fsync'd
        # commit, and a route on the event loop must never wait on the disk
        "last_result_id": w.last_result_id,
        # the NATS JetStream publisher (service/fleet.py): broker state and publish lag
        "fleet": ctx.fleet.health() if ctx.fleet is not None else None,
    }


@router.get("/metrics", response_class=Response, responses={200: {"content": {CONTENT_TYPE_LATEST: {}}}})
async def metrics(ctx: CtxDep) -> Response:
    """Prometheus metrics: results, codes, scan time, clients, the driver's buffers, limits."""
    ctx.metrics.clients.set(len(ctx.broadcaster.subscribers))
    ctx.metrics.dropped.set(ctx.worker.state.frames_dropped)
    ctx.metrics.observe_driver(ctx.driver.stats.to_dict())
    return Response(generate_latest(ctx.metrics.registry), media_type=CONTENT_TYPE_LATEST)
