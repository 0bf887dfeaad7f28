"""Results as they come: the websocket ``/ws/results`` and server-sent events ``/events``.

Both catch up from the journal after the client's last id, then follow the broadcaster;
each client has its own bounded queue (``client_queue``), and a client that overflows it, or
takes no data for ``stream_send_timeout_s``, is dropped (websocket close 1013, SSE an
``overflow`` event) and reconnects with ``after``. Subscribers beyond ``max_stream_clients``
are refused. Records are sent as the REST API writes them (``strict_json``).

The websocket is on its own router, :data:`ws_router`: it checks its token itself
(``WsSubprotocolDep``), since a browser offers it as a subprotocol, not a header.
"""

from __future__ import annotations

import asyncio
import contextlib
from typing import Annotated, Any

from fastapi import APIRouter, Header, Query, WebSocket, WebSocketDisconnect, WebSocketException, status
from fastapi.exceptions import HTTPException
from fastapi.responses import Response, StreamingResponse
from pydantic_core import to_json

from ..context import ServiceContext
from .deps import MAX_ID, CtxDep, WsSubprotocolDep, in_journal_pool, refusals

router = APIRouter(tags=["stream"])
ws_router = APIRouter(tags=["stream"])


HEARTBEAT = object()  # what _stream yields when nothing came for heartbeat_s
OVERFLOW = None  # what _stream yields when the client's queue overflowed


def strict_json(row: Any) -> str:
    """JSON as the REST API writes it (pydantic's encoder): NaN and infinities become null,
    never the ``NaN`` that ``json.dumps`` writes and ``JSON.parse`` refuses."""
    return to_json(row, inf_nan_mode="null").decode()


async def _stream(c: ServiceContext, *, after: int, sub: Any, heartbeat_s: float | None = None) -> Any:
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


def _subscribe(c: ServiceContext) -> Any:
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


@ws_router.websocket("/ws/results")
async def ws_results(
    websocket: WebSocket,
    c: CtxDep,
    subprotocol: WsSubprotocolDep,
    after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
) -> None:
    """Results with an id above ``after``, then live ones, one JSON text message each. A
    wrong token or ``after`` is refused at the handshake (close 1008: HTTP 403), as is a
    client beyond ``max_stream_clients`` (1013)."""
    sub = _subscribe(c)
    if sub is None:
        raise WebSocketException(status.WS_1013_TRY_AGAIN_LATER, "too many streaming clients")
    try:
        await websocket.accept(subprotocol=subprotocol)
        sender = asyncio.create_task(_send_results(websocket, c, after=after, sub=sub))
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


async def _close_or_abort(websocket: WebSocket, c: ServiceContext, *, code: int, reason: str) -> None:
    """Close with a timeout: a close frame queues behind whatever a stalled client never
    read, so after ``stream_close_timeout_s`` the connection is aborted instead."""
    try:
        await asyncio.wait_for(websocket.close(code=code, reason=reason), c.settings.stream_close_timeout_s)
    except (TimeoutError, RuntimeError, WebSocketDisconnect):
        _abort(websocket.scope)


async def _send_results(websocket: WebSocket, c: ServiceContext, *, after: int, sub: Any) -> None:
    timeout_s = c.settings.stream_send_timeout_s
    stream = _stream(c, after=after, sub=sub)
    try:
        async for row in stream:
            if row is OVERFLOW:
                c.broadcaster.unsubscribe(sub)
                await _close_or_abort(
                    websocket, c, code=1013, reason="client too slow: queue overflowed; reconnect with after"
                )
                return
            try:
                # a client that stops reading fills the socket; it must not hold its sender forever
                await asyncio.wait_for(websocket.send_text(strict_json(row)), timeout_s)
            except TimeoutError:
                c.broadcaster.overflows += 1  # counted with the queue overflows: a dropped slow client
                c.broadcaster.unsubscribe(sub)
                await _close_or_abort(
                    websocket, c, code=1013, reason="client too slow: send timed out; reconnect with after"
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


@router.get(
    "/events",
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {}}, "description": "results as server-sent events"},
        **refusals(422, (503, "max_stream_clients connected (Retry-After)")),
    },
)
async def events(
    c: CtxDep,
    after: Annotated[int, Query(ge=0, le=MAX_ID)] = 0,
    last_event_id: Annotated[
        int | None, Header(ge=0, le=MAX_ID, description="an EventSource's reconnect id: the last id it read")
    ] = None,
) -> Response:
    """Results with an id above ``after`` (or ``Last-Event-ID``) from the journal, then live,
    as server-sent events (``id:`` the result's id); a comment every ``sse_heartbeat_s``; an
    ``overflow`` event, and the end, when the client fell behind its queue."""
    if last_event_id is not None:
        after = max(after, last_event_id)
    sub = _subscribe(c)
    if sub is None:
        raise HTTPException(503, "too many streaming clients", headers={"Retry-After": "5"})

    def dropped() -> None:
        c.broadcaster.overflows += 1
        c.broadcaster.unsubscribe(sub)

    async def gen() -> Any:
        stream = _stream(c, after=after, sub=sub, heartbeat_s=c.settings.sse_heartbeat_s)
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
