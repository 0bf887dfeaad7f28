"""HTTP, server-sent-event and websocket routes.

``/health`` is public; everything else is behind the bearer token when one is set (the app
adds that dependency to :data:`api`). Bad input gets 400/413/415 with a JSON error body.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import time
from collections.abc import AsyncIterator
from typing import Annotated, Any

import cv2
from fastapi import APIRouter, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import Response, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from pipeline.decode import to_gray8

from .settings import LIVE_SETTINGS, Settings, format_errors
from .uploads import UploadRefused, check_declared, sniff

public = APIRouter()
api = APIRouter()

SEND_TIMEOUT_S = 5.0  # a streaming client that accepts nothing for this long is dropped
PREVIEW_SIDE = 512
UPLOAD_TYPES = {
    "image/png": ".png",
    "image/tiff": ".tiff",
    "application/x-npy": ".npy",
    "application/octet-stream": None,  # sniffed
}


def ctx(request: Request) -> Any:
    return request.app.state.ctx


@public.get("/health")
async def health(request: Request) -> dict[str, Any]:
    c = ctx(request)
    w = c.worker.state
    now = time.monotonic()
    stats = c.driver.stats.to_dict()
    c.metrics.dropped.set(w.frames_dropped)
    c.metrics.observe_driver(stats)
    status = "ok" if w.state == "running" else w.state
    return {
        "status": status,
        "driver": {"id": c.driver.camera_id, "gone": bool(getattr(c.driver, "gone", False)), **stats},
        "worker": {
            "state": w.state,
            "frames_captured": w.frames_captured,
            "frames_dropped": w.frames_dropped,
            "frames_scanned": w.frames_scanned,
            "scan_errors": w.scan_errors,
            "journal_errors": w.journal_errors,
            "last_error": w.last_error,
            "lag_s": w.last_lag_s,
            "last_scan_ms": w.last_scan_ms,
            "since_last_result_s": None if w.last_result_s is None else now - w.last_result_s,
        },
        "uploads": c.uploads.stats(),
        "clients": len(c.broadcaster.subscribers),
        "client_overflows": c.broadcaster.overflows,
        "last_result_id": c.journal.last_id(),
        # the NATS JetStream publisher (service/fleet.py): broker state and publish lag
        "fleet": fleet.health() if (fleet := getattr(request.app.state, "fleet", None)) else None,
    }


@api.get("/metrics")
async def metrics(request: Request) -> Response:
    c = ctx(request)
    c.metrics.clients.set(len(c.broadcaster.subscribers))
    c.metrics.dropped.set(c.worker.state.frames_dropped)
    c.metrics.observe_driver(c.driver.stats.to_dict())
    return Response(generate_latest(c.metrics.registry), media_type=CONTENT_TYPE_LATEST)


@api.get("/results")
async def results(
    request: Request,
    after: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    rows = ctx(request).journal.after(after, limit)
    return {"results": rows, "last_id": rows[-1]["id"] if rows else after}


@api.get("/results/latest")
async def latest(request: Request) -> dict[str, Any]:
    row = ctx(request).journal.latest()
    if row is None:
        raise HTTPException(404, "no result yet")
    return row


@api.get("/results/{result_id}")
async def result(request: Request, result_id: int) -> dict[str, Any]:
    row = ctx(request).journal.get(result_id)
    if row is None:
        raise HTTPException(404, f"no result {result_id}")
    return row


async def _read_bounded(request: Request, limit: int) -> bytes:
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"upload larger than {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def _multipart_frame(request: Request, body: bytes) -> tuple[bytes, str]:
    """The frame part of a multipart/form-data body (field ``frame``, or its only file)."""

    async def once() -> AsyncIterator[bytes]:
        yield body

    try:
        form = await MultiPartParser(request.headers, once(), max_files=1, max_fields=8).parse()
    except (MultiPartException, ValueError, KeyError) as exc:
        raise HTTPException(400, f"invalid multipart body: {exc}".splitlines()[0][:200]) from None
    files = [v for v in form.values() if isinstance(v, UploadFile)]
    part = form.get("frame") if isinstance(form.get("frame"), UploadFile) else (files[0] if files else None)
    if not isinstance(part, UploadFile):
        raise HTTPException(400, "multipart body without a file part; send it as field 'frame'")
    data = await part.read()
    await form.close()
    ctype = (part.content_type or "application/octet-stream").split(";")[0].strip().lower()
    return data, ctype if ctype in UPLOAD_TYPES else "application/octet-stream"


@api.post("/scan")
async def scan_upload(request: Request) -> dict[str, Any]:
    c = ctx(request)
    limit = c.settings.max_upload_bytes
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > limit:
        raise HTTPException(413, f"upload larger than {limit} bytes")
    ctype = request.headers.get("content-type", "application/octet-stream").split(";")[0].strip().lower()
    if ctype not in UPLOAD_TYPES and ctype != "multipart/form-data":
        raise HTTPException(
            415,
            f"unsupported content type {ctype[:64]!r}; send image/png, image/tiff, application/x-npy "
            "or multipart/form-data",
        )
    body = await _read_bounded(request, limit)
    if ctype == "multipart/form-data":
        body, ctype = await _multipart_frame(request, body)
    suffix = sniff(body)
    expected = UPLOAD_TYPES[ctype]
    if suffix is None or (expected is not None and suffix != expected):
        raise HTTPException(
            415,
            "the body is not a PNG, TIFF or .npy frame"
            if suffix is None
            else "content type and body disagree",
        )
    camera, options = c.camera, c.worker.options
    max_pixels = c.settings.max_upload_pixels or camera.shape[0] * camera.shape[1]
    try:
        shape = check_declared(body, suffix, max_pixels)
        return await c.uploads.run(body, suffix, shape, camera, options, request.is_disconnected)
    except UploadRefused as exc:
        headers = None if exc.retry_after_s is None else {"Retry-After": str(int(exc.retry_after_s))}
        raise HTTPException(exc.status, exc.message, headers=headers) from None


@api.get("/config")
async def get_config(request: Request) -> dict[str, Any]:
    s = ctx(request).settings
    return {k: getattr(s, k) for k in LIVE_SETTINGS}


@api.put("/config")
async def put_config(request: Request) -> dict[str, Any]:
    c = ctx(request)
    try:
        change = await request.json()
    except json.JSONDecodeError:
        raise HTTPException(400, "the body must be a JSON object") from None
    if not isinstance(change, dict):
        raise HTTPException(400, "the body must be a JSON object")
    fixed = sorted(set(change) - set(LIVE_SETTINGS))
    if fixed:
        raise HTTPException(400, f"not changeable while running: {', '.join(fixed)}")
    current = c.settings.model_dump()
    current.update(change)
    try:
        new = Settings.model_validate(current)
        options = new.scan_options()
    except (ValidationError, ValueError) as exc:
        raise HTTPException(400, format_errors(exc)) from None
    c.settings = new
    c.worker.update_options(options, new.repeat_window_s, new.accumulate_frames, new.motion_threshold)
    return {k: getattr(new, k) for k in LIVE_SETTINGS}


@api.get("/frames/latest.png")
async def latest_frame(request: Request, stage: str = "recon") -> Response:
    if stage not in ("raw", "bp", "recon"):
        raise HTTPException(400, "stage must be raw, bp or recon")
    image = ctx(request).worker.latest_images.get(stage)
    if image is None:
        raise HTTPException(404, "no frame yet")
    gray = to_gray8(image)
    scale = PREVIEW_SIDE / max(gray.shape)
    if scale < 1:
        gray = cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, png = cv2.imencode(".png", gray)
    if not ok:
        raise HTTPException(500, "cannot encode the preview")
    return Response(png.tobytes(), media_type="image/png", headers={"Cache-Control": "no-store"})


@api.get("/focus/latest")
async def latest_focus(request: Request) -> dict[str, Any]:
    focus = ctx(request).worker.latest_focus
    if focus is None:
        raise HTTPException(404, "no frame yet")
    return focus


async def _stream(request_ctx: Any, after: int) -> Any:
    """Results after ``after`` from the journal, then live ones; ``None`` ends the stream."""
    sub = request_ctx.broadcaster.subscribe()
    try:
        last = after
        while True:  # catch up from the journal first; the subscription holds what comes meanwhile
            rows = await asyncio.to_thread(request_ctx.journal.after, last, 500)
            for row in rows:
                yield row
                last = row["id"]
            if len(rows) < 500:
                break
        while True:
            batch = await sub.next_batch()
            if not batch:
                yield None  # overflowed
                return
            for row in batch:
                if row.get("id") is None or row["id"] > last:
                    yield row
                    if row.get("id") is not None:
                        last = row["id"]
    finally:
        request_ctx.broadcaster.unsubscribe(sub)


async def ws_results(websocket: WebSocket, after: int = 0) -> None:
    if not await websocket.app.state.authorise_ws(websocket):
        await websocket.close(code=1008, reason="missing or wrong token")
        return
    await websocket.accept()
    sender = asyncio.create_task(_send_results(websocket, max(0, after)))
    try:
        # the client sends nothing; reading is how a disconnect is noticed at once, so the
        # sender does not wait on a dead socket for the next result
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                break
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        sender.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await sender


async def _send_results(websocket: WebSocket, after: int) -> None:
    c = websocket.app.state.ctx
    try:
        async for row in _stream(c, after):
            if row is None:
                await websocket.close(
                    code=1013, reason="client too slow: queue overflowed; reconnect with after"
                )
                return
            try:
                # a client that stops reading fills the socket; it must not hold its sender forever
                await asyncio.wait_for(websocket.send_text(json.dumps(row)), SEND_TIMEOUT_S)
            except TimeoutError:
                c.broadcaster.overflows += 1  # counted with the queue overflows: a dropped slow client
                await websocket.close(
                    code=1013, reason="client too slow: send timed out; reconnect with after"
                )
                return
    except (WebSocketDisconnect, RuntimeError):
        return


@api.get("/events")
async def events(request: Request, after: Annotated[int, Query(ge=0)] = 0) -> StreamingResponse:
    c = ctx(request)
    header_id = request.headers.get("last-event-id")
    if header_id and header_id.isdigit():
        after = max(after, int(header_id))

    async def gen() -> Any:
        async for row in _stream(c, after):
            if row is None:
                yield "event: overflow\ndata: {}\n\n"
                return
            yield f"id: {row.get('id')}\ndata: {json.dumps(row)}\n\n"

    return StreamingResponse(gen(), media_type="text/event-stream", headers={"Cache-Control": "no-store"})


__all__ = ["api", "public", "ws_results"]
