"""HTTP, server-sent-event and websocket routes.

``/health`` is public; everything else is behind the bearer token when one is set (the app
adds that dependency to :data:`api`). Bad input gets 400/413/415 with a JSON error body.
"""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncGenerator
from typing import Annotated, Any

import cv2
from fastapi import APIRouter, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi import Path as FastPath
from fastapi.responses import Response, StreamingResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from pydantic_core import to_json
from starlette.datastructures import UploadFile
from starlette.formparsers import MultiPartException, MultiPartParser

from pipeline.decode import to_gray8

from .live_config import MAX_BODY_BYTES as MAX_CONFIG_BYTES
from .live_config import ConfigError, parse_change, validate_change
from .schema import Result, ResultPage, ScanRecord
from .settings import LIVE_SETTINGS, Settings, format_errors
from .uploads import UploadRefused, check_declared, sniff

public = APIRouter()
api = APIRouter()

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
    problems = c.health.problems(c.worker, now)
    status = w.state
    if w.state == "running":
        status = "degraded" if problems else "ok"
    return {
        "status": status,
        "problems": problems,
        "driver": {"id": c.driver.camera_id, "gone": bool(c.driver.gone), **stats},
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
            "since_last_result_s": None if w.last_result_s is None else now - w.last_result_s,
        },
        "uploads": c.uploads.stats(),
        "retention": c.retention.stats(),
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


MAX_ID = 2**63 - 1  # SQLite's INTEGER; a larger id is a client error, never a 500


async def in_journal_pool(c: Any, fn: Any, *args: Any) -> Any:
    """Run a journal call on the journal's own executor: never on the event loop's thread
    (it waits on the worker's FULL-sync writes) and never on asyncio's default pool, which
    anything else may fill."""
    return await asyncio.get_running_loop().run_in_executor(c.journal_pool, fn, *args)


@api.get("/results", response_model=ResultPage)
async def results(
    request: Request,
    after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
) -> dict[str, Any]:
    c = ctx(request)
    rows = await in_journal_pool(c, c.journal.after, after, limit)
    return {"results": rows, "last_id": rows[-1]["id"] if rows else after}


@api.get("/results/latest", response_model=Result)
async def latest(request: Request) -> dict[str, Any]:
    c = ctx(request)
    row = await in_journal_pool(c, c.journal.latest)
    if row is None:
        raise HTTPException(404, "no result yet")
    return row


@api.get("/results/{result_id}", response_model=Result)
async def result(request: Request, result_id: Annotated[int, FastPath(ge=0, le=MAX_ID)]) -> dict[str, Any]:
    c = ctx(request)
    row = await in_journal_pool(c, c.journal.get, result_id)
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

    async def once() -> AsyncGenerator[bytes, None]:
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


@api.post("/scan", response_model=ScanRecord)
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
    """Change live settings; on any error the running configuration stays as it was."""
    c = ctx(request)
    try:
        body = await _read_bounded(request, MAX_CONFIG_BYTES)
        change = parse_change(body)
    except ConfigError as exc:
        raise HTTPException(400, str(exc)) from None
    fixed = sorted(set(change) & (set(Settings.model_fields) - set(LIVE_SETTINGS)))
    if fixed:
        raise HTTPException(400, f"not changeable while running: {', '.join(fixed)}")
    current = {k: getattr(c.settings, k) for k in LIVE_SETTINGS}
    try:
        live = validate_change(current, change, c.camera.shape)
        new = c.settings.model_copy(update=live.model_dump())
        options = new.scan_options()
    except (ValidationError, ValueError) as exc:
        raise HTTPException(400, format_errors(exc)) from None
    c.worker.update_options(options, new.repeat_window_s, new.accumulate_frames, new.motion_threshold)
    c.settings = new
    return {k: getattr(new, k) for k in LIVE_SETTINGS}


@api.get("/frames/latest.png")
async def latest_frame(request: Request, stage: str = "recon") -> Response:
    if stage not in ("raw", "bp", "recon"):
        raise HTTPException(400, "stage must be raw, bp or recon")
    image = ctx(request).worker.latest_images.get(stage)
    if image is None:
        raise HTTPException(404, "no frame yet")
    gray: Any = to_gray8(image)  # cv2.resize returns a wider dtype in its stubs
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


HEARTBEAT = object()  # what _stream yields when nothing came for heartbeat_s
OVERFLOW = None  # what _stream yields when the client's queue overflowed


def strict_json(row: Any) -> str:
    """JSON as the REST API writes it (pydantic's encoder): NaN and infinities become null,
    never the ``NaN`` that ``json.dumps`` writes and ``JSON.parse`` refuses."""
    return to_json(row, inf_nan_mode="null").decode()


async def _stream(c: Any, after: int, sub: Any, heartbeat_s: float | None = None) -> Any:
    """Results after ``after`` from the journal, then live ones from ``sub``; yields
    :data:`OVERFLOW` (and ends) when the client overflowed, :data:`HEARTBEAT` after
    ``heartbeat_s`` without a result."""
    last = after
    while True:  # catch up from the journal first; the subscription holds what comes meanwhile
        rows = await in_journal_pool(c, c.journal.after, last, 500)
        for row in rows:
            yield row
            last = row["id"]
        if len(rows) < 500:
            break
    while True:
        try:
            batch = await asyncio.wait_for(sub.next_batch(), heartbeat_s)
        except TimeoutError:
            yield HEARTBEAT
            continue
        if not batch:
            yield OVERFLOW
            return
        for row in batch:
            if row.get("id") is None or row["id"] > last:
                yield row
                if row.get("id") is not None:
                    last = row["id"]


def _subscribe(c: Any) -> Any:
    """A new streaming subscription, or None when ``max_stream_clients`` are connected."""
    if len(c.broadcaster.subscribers) >= c.settings.max_stream_clients:
        c.broadcaster.refused += 1
        return None
    return c.broadcaster.subscribe()


def _abort(scope: Any) -> None:
    """Drop a connection at once (RST), without flushing what the peer never read: a stalled
    peer would hold a graceful close forever. The transport is put in the scope by the app's
    outermost middleware; without it uvicorn's own close timer remains."""
    transport = scope.get("fzascan.transport")
    if transport is not None:
        transport.abort()


async def ws_results(websocket: WebSocket, after: int = 0) -> None:
    if not await websocket.app.state.authorise_ws(websocket):
        await websocket.close(code=1008, reason="missing or wrong token")
        return
    if not 0 <= after <= MAX_ID:
        await websocket.close(code=1008, reason=f"after must be in 0..{MAX_ID}")  # 403 at the handshake
        return
    c = websocket.app.state.ctx
    sub = _subscribe(c)
    if sub is None:
        await websocket.close(code=1013, reason="too many streaming clients")  # 403 at the handshake
        return
    try:
        await websocket.accept(subprotocol=getattr(websocket.state, "subprotocol", None))
        sender = asyncio.create_task(_send_results(websocket, c, after, sub))
        try:
            # the client sends nothing; reading is how a disconnect is noticed at once, so the
            # sender does not wait on a dead socket for the next result
            while not sender.done():
                receiver = asyncio.ensure_future(websocket.receive())
                await asyncio.wait({receiver, sender}, return_when=asyncio.FIRST_COMPLETED)
                if not receiver.done():
                    receiver.cancel()
                    break
                if receiver.result()["type"] == "websocket.disconnect":
                    break
        except (WebSocketDisconnect, RuntimeError):
            pass
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
    finally:
        c.broadcaster.unsubscribe(sub)


async def _close_or_abort(websocket: WebSocket, c: Any, code: int, reason: str) -> None:
    """Close with a timeout: a close frame queues behind whatever a stalled client never
    read, so after ``stream_close_timeout_s`` the connection is aborted instead."""
    try:
        await asyncio.wait_for(websocket.close(code=code, reason=reason), c.settings.stream_close_timeout_s)
    except (TimeoutError, RuntimeError, WebSocketDisconnect):
        _abort(websocket.scope)


async def _send_results(websocket: WebSocket, c: Any, after: int, sub: Any) -> None:
    timeout_s = c.settings.stream_send_timeout_s
    stream = _stream(c, after, sub)
    try:
        async for row in stream:
            if row is OVERFLOW:
                c.broadcaster.unsubscribe(sub)
                await _close_or_abort(
                    websocket, c, 1013, "client too slow: queue overflowed; reconnect with after"
                )
                return
            try:
                # a client that stops reading fills the socket; it must not hold its sender forever
                await asyncio.wait_for(websocket.send_text(strict_json(row)), timeout_s)
            except TimeoutError:
                c.broadcaster.overflows += 1  # counted with the queue overflows: a dropped slow client
                c.broadcaster.unsubscribe(sub)
                await _close_or_abort(
                    websocket, c, 1013, "client too slow: send timed out; reconnect with after"
                )
                return
    except (WebSocketDisconnect, RuntimeError, OSError):
        return
    finally:
        await stream.aclose()


class _TimedStreamingResponse(StreamingResponse):
    """A streaming response whose every write must finish within ``send_timeout_s``; a
    client that stops reading is aborted (``on_timeout`` is told first)."""

    def __init__(self, content: Any, send_timeout_s: float, on_timeout: Any, **kw: Any) -> None:
        super().__init__(content, **kw)
        self.send_timeout_s = send_timeout_s
        self.on_timeout = on_timeout

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        async def timed_send(message: Any) -> None:
            try:
                await asyncio.wait_for(send(message), self.send_timeout_s)
            except TimeoutError:
                self.on_timeout()
                _abort(scope)
                raise OSError("client too slow: send timed out") from None

        with contextlib.suppress(OSError):
            await super().__call__(scope, receive, timed_send)


@api.get("/events")
async def events(request: Request, after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0) -> Response:
    c = ctx(request)
    header_id = request.headers.get("last-event-id")
    if header_id:
        if not (header_id.isascii() and header_id.isdigit() and int(header_id) <= MAX_ID):
            raise HTTPException(400, f"Last-Event-ID must be a result id in 0..{MAX_ID}")
        after = max(after, int(header_id))
    sub = _subscribe(c)
    if sub is None:
        raise HTTPException(503, "too many streaming clients", headers={"Retry-After": "5"})

    def dropped() -> None:
        c.broadcaster.overflows += 1
        c.broadcaster.unsubscribe(sub)

    async def gen() -> Any:
        stream = _stream(c, after, sub, heartbeat_s=c.settings.sse_heartbeat_s)
        try:
            async for row in stream:
                if row is OVERFLOW:
                    yield "event: overflow\ndata: {}\n\n"
                    return
                if row is HEARTBEAT:
                    yield ": heartbeat\n\n"  # an SSE comment: keeps proxies open, finds dead peers
                    continue
                yield f"id: {row.get('id')}\ndata: {strict_json(row)}\n\n"
        finally:
            await stream.aclose()
            c.broadcaster.unsubscribe(sub)

    return _TimedStreamingResponse(
        gen(),
        c.settings.stream_send_timeout_s,
        dropped,
        media_type="text/event-stream",
        headers={"Cache-Control": "no-store"},
    )


__all__ = ["api", "public", "ws_results"]
