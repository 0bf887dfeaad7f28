"""The routes' dependencies, as the FastAPI template declares them: type aliases that a
route names in its signature, so the signature shows everything the route uses.

- :data:`CtxDep`: the running service (:class:`~service.context.ServiceContext`), set up by the
  app's lifespan.
- :data:`SettingsDep`: the settings in force: ``ctx.settings``, the one settings object that
  ``PUT /config`` replaces and every route and both token checks read, so a change is seen
  by all of them at once.
- :func:`require_token`: the bearer-token check of every HTTP route but ``/health`` (added
  by :mod:`service.api` to the routers, never per route); 401 with a JSON error.
- :data:`WsSubprotocolDep`: the websocket's token check. A browser cannot set headers on a
  websocket, so the token also comes as the ``fzascan.bearer.<base64url>`` subprotocol or,
  for old clients, ``?token=`` (scrubbed from the logs); refused, the handshake is closed
  with 1008 (HTTP 403). Its value is the subprotocol to accept with.
"""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

from fastapi import Depends, HTTPException, Request, Security, WebSocket, WebSocketException, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from starlette.requests import HTTPConnection

from ..context import ServiceContext
from ..schema import Error
from ..security import SUBPROTOCOL, client_certificate, same_secret, subprotocol_token
from ..settings import Settings

T = TypeVar("T")

#: what each refusal means where a route does not say more
REFUSED = {
    400: "a request the route cannot take (the body, or a Host this service does not serve)",
    401: "missing or wrong bearer token",
    403: "a cross-origin request: an Origin that is not this service's page nor allowed",
    404: "nothing there yet",
    409: "valid on its own, but in conflict with the configuration in force or the camera",
    413: "a body larger than the route's limit",
    415: "an unsupported content type, or a body that is not of its type",
    422: "a parameter outside its declared type or bounds",
    503: "busy: retry after the Retry-After header's seconds",
}


def refusals(*codes: int | tuple[int, str]) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` for refusals, each with the :class:`~service.schema.Error` body:
    a status code (described by :data:`REFUSED`) or a ``(code, description)`` pair."""
    out: dict[int | str, dict[str, Any]] = {}
    for item in codes:
        code, description = item if isinstance(item, tuple) else (item, REFUSED[item])
        out[code] = {"model": Error, "description": description}
    return out


#: what the Host and Origin guard (service.security.HostOriginGuard) answers on every route
GUARD_REFUSALS = refusals(400, 403)

#: SQLite's INTEGER; a larger id is a client error, never a 500
MAX_ID = 2**63 - 1

#: the ``Authorization: Bearer`` header (and the OpenAPI security scheme it documents)
bearer = HTTPBearer(auto_error=False, description="FZASCAN_TOKEN, when the service has one")


def get_ctx(conn: HTTPConnection) -> ServiceContext:
    ctx: ServiceContext = conn.app.state.ctx
    return ctx


CtxDep = Annotated[ServiceContext, Depends(get_ctx)]


def get_settings(ctx: CtxDep) -> Settings:
    return ctx.settings


SettingsDep = Annotated[Settings, Depends(get_settings)]
BearerDep = Annotated[HTTPAuthorizationCredentials | None, Security(bearer)]


def _token_matches(settings: Settings, credentials: HTTPAuthorizationCredentials | None) -> bool:
    token = settings.token
    if token is None:
        return True
    return credentials is not None and same_secret(credentials.credentials, token.get_secret_value())


async def require_token(request: Request, settings: SettingsDep, credentials: BearerDep) -> None:
    """Refuse an HTTP request without the service's bearer token (when it has one) or a
    verified client certificate (``FZASCAN_TLS_CLIENT_CA``), which stands in for it."""
    if client_certificate(request.scope) is None and not _token_matches(settings, credentials):
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing or wrong bearer token")


async def websocket_subprotocol(
    websocket: WebSocket, settings: SettingsDep, credentials: BearerDep
) -> str | None:
    """The subprotocol to accept the websocket with, after its token is checked (header,
    subprotocol or query); a refused one is closed with 1008 before it is accepted."""
    offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",")]
    subprotocol = SUBPROTOCOL if SUBPROTOCOL in offered else None
    token = settings.token
    certified = client_certificate(websocket.scope) is not None
    if token is None or certified or _token_matches(settings, credentials):
        return subprotocol
    expected = token.get_secret_value()
    offered_token = subprotocol_token(offered)
    query = websocket.query_params.get("token")
    if (offered_token is not None and same_secret(offered_token, expected)) or (
        query is not None and same_secret(query, expected)
    ):
        return subprotocol
    raise WebSocketException(status.WS_1008_POLICY_VIOLATION, "missing or wrong token")


WsSubprotocolDep = Annotated[str | None, Depends(websocket_subprotocol)]


async def read_bounded(request: Request, limit: int) -> bytes:
    """The request's body, refused with 413 as soon as it passes ``limit`` bytes (whatever
    its Content-Length said)."""
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise HTTPException(413, f"upload larger than {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


async def in_journal_pool(ctx: ServiceContext, fn: Callable[..., T], *args: Any) -> T:
    """Run a journal call on the journal's own executor: never on the event loop's thread
    (it waits on the worker's FULL-sync writes) and never on asyncio's default pool, which
    anything else may fill."""
    return await asyncio.get_running_loop().run_in_executor(ctx.journal_pool, fn, *args)


__all__ = [
    "GUARD_REFUSALS",
    "MAX_ID",
    "REFUSED",
    "CtxDep",
    "SettingsDep",
    "WsSubprotocolDep",
    "get_ctx",
    "get_settings",
    "in_journal_pool",
    "read_bounded",
    "refusals",
    "require_token",
    "websocket_subprotocol",
]
