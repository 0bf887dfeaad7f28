"""Who may talk to the service: bearer tokens, the Host and Origin allow-lists, and keeping
credentials out of the logs.

- **Tokens** are compared as UTF-8 bytes in constant time (``hmac.compare_digest`` refuses
  non-ASCII ``str``). A websocket client that cannot set headers (a browser) offers the token
  as a subprotocol, ``fzascan.bearer.<base64url(token)>`` beside ``fzascan``; the server
  answers with ``fzascan``, so the token never appears in a URL.
- **Host.** A page that rebinds its own DNS name to 127.0.0.1 reaches the service with its
  own name in ``Host``; only the names in the allow-list are served (default: the bind address
  and the loopback names; ``*`` when bound to every interface, where a token is required).
- **Origin.** A browser names the page that makes a request in ``Origin``; one that is not
  this service's own origin (or listed) is refused, so no other page in the kiosk's browser
  can read the stream or start scans, with or without a token. Requests without ``Origin``
  (curl, scripts) are not browsers acting for another site.
- **Client certificates.** Where the server requires them (``FZASCAN_TLS_CLIENT_CA``,
  :mod:`service.tls`), every connection that reaches the app has presented a certificate the
  CA signed; :func:`client_certificate` reads it from the connection, and it stands in for
  the token in both token checks.
- **Logs.** Uvicorn logs every request's path with its query string; ``token`` values in it
  are replaced before any handler sees the record.
"""

from __future__ import annotations

import base64
import hmac
import logging
import re
from collections.abc import Iterable
from typing import Any
from urllib.parse import urlsplit

from starlette.datastructures import Headers

SUBPROTOCOL = "fzascan"
BEARER_PREFIX = "fzascan.bearer."
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
WILDCARD_BINDS = ("0.0.0.0", "::", "")


def same_secret(given: str, expected: str) -> bool:
    """Constant-time comparison of two secrets as UTF-8 bytes (any text, never a TypeError)."""
    return hmac.compare_digest(
        given.encode("utf-8", "surrogatepass"), expected.encode("utf-8", "surrogatepass")
    )


def subprotocol_token(offered: Iterable[str]) -> str | None:
    """The token a websocket client offered as ``fzascan.bearer.<base64url>``, if any."""
    for item in offered:
        if item.startswith(BEARER_PREFIX):
            raw = item[len(BEARER_PREFIX) :]
            try:
                return base64.urlsafe_b64decode(raw + "=" * (-len(raw) % 4)).decode("utf-8")
            except (ValueError, UnicodeDecodeError):
                return ""
    return None


def client_certificate(scope: Any) -> dict[str, Any] | None:
    """The verified certificate the connection's TLS client presented, or None (plain HTTP,
    no client certificates required). ``ssl`` gives a certificate's fields only once it has
    been verified against the CA; the transport is the one :class:`~service.app.ServiceApp`
    puts in the scope."""
    transport = scope.get("fzascan.transport")
    if transport is None:
        return None
    cert = transport.get_extra_info("peercert")
    return dict(cert) if cert else None


def default_hosts(bind_host: str) -> list[str]:
    if bind_host in WILDCARD_BINDS:
        return ["*"]
    return sorted({bind_host.strip("[]").lower(), *LOOPBACK_NAMES})


def _hostname(netloc: str) -> str:
    """The host part of ``host[:port]`` or ``[v6]:port``, lower case."""
    netloc = netloc.strip().lower()
    if netloc.startswith("["):
        return netloc[1 : netloc.find("]")] if "]" in netloc else netloc
    return netloc.rsplit(":", 1)[0] if netloc.count(":") == 1 else netloc


class HostOriginGuard:
    """ASGI middleware refusing a ``Host`` not in ``hosts`` (400) and a cross-site ``Origin``
    (403; a websocket is refused at its handshake)."""

    def __init__(self, app: Any, hosts: list[str], origins: list[str]) -> None:
        self.app = app
        self.any_host = "*" in hosts
        self.hosts = {h.strip("[]").lower() for h in hosts}
        self.origins = {o.rstrip("/").lower() for o in origins}

    def verdict(self, headers: Headers) -> tuple[int, str] | None:
        host = headers.get("host", "")
        if not self.any_host and _hostname(host) not in self.hosts:
            return 400, "host not allowed"
        origin = headers.get("origin")
        if origin is None:
            return None
        origin = origin.rstrip("/").lower()
        if origin in self.origins:
            return None
        parts = urlsplit(origin)
        if parts.scheme in ("http", "https", "ws", "wss") and parts.netloc == host.strip().lower():
            return None  # the service's own page
        return 403, "cross-origin request refused"

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        refused = self.verdict(Headers(scope=scope))
        if refused is None:
            await self.app(scope, receive, send)
            return
        status, message = refused
        if scope["type"] == "websocket":
            await send({"type": "websocket.close", "code": 1008, "reason": message})  # 403
            return
        from starlette.responses import JSONResponse

        await JSONResponse({"error": message}, status_code=status)(scope, receive, send)


_QUERY_SECRET = re.compile(r"([?&](?:token|access_token)=)[^&\s\"']*", re.IGNORECASE)


def scrub(text: str) -> str:
    """``text`` with the values of ``token=`` query parameters replaced."""
    return _QUERY_SECRET.sub(r"\1[redacted]", text)


class ScrubQuerySecrets(logging.Filter):
    """Rewrites a record's message and arguments so no query-string token reaches a handler
    (uvicorn's access formatter reads the arguments, so they stay a tuple of the same shape)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = scrub(record.msg)
        if isinstance(record.args, tuple):
            record.args = tuple(scrub(a) if isinstance(a, str) else a for a in record.args)
        return True


def install_log_scrubber() -> None:
    """Attach :class:`ScrubQuerySecrets` to uvicorn's loggers (once)."""
    for name in ("uvicorn.access", "uvicorn.error"):
        logger = logging.getLogger(name)
        if not any(isinstance(f, ScrubQuerySecrets) for f in logger.filters):
            logger.addFilter(ScrubQuerySecrets())
