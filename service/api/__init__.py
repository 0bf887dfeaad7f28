"""The service's HTTP surface: one router per concern, each declaring its routes with typed
dependencies (:mod:`service.api.deps`) and response models (:mod:`service.schema`).

=================  ==========================================================  ==========
module             routes                                                      token
=================  ==========================================================  ==========
``health``         ``GET /health``                                             no
                   ``GET /metrics``                                            yes
``results``        ``GET /results``, ``/results/latest``, ``/results/{id}``,  yes
                   ``/frames/latest.png``, ``/focus/latest``
``scan``           ``POST /scan``                                              yes
``config``         ``GET /config``, ``PUT /config``                            yes
``stream``         ``GET /events``                                             yes
                   ``WS /ws/results``                                          its own
``web``            the kiosk page at ``/`` (static files, mounted last)        no
=================  ==========================================================  ==========

:data:`router` holds them all; the HTTP routes behind the token get
:func:`~service.api.deps.require_token` here, once, not per route, and with it their
documented 401. A new route goes on its concern's router (or a new module's, included
below), names what it uses as ``CtxDep`` / ``SettingsDep`` parameters, declares its
``response_model`` and the refusals it can answer (:func:`~service.api.deps.refusals`).

:func:`install` puts the routes on the app with the two things that make ``/openapi.json``
the server's own contract: every refusal's body is a :class:`~service.schema.Error`
(``{"error": "..."}``, whichever layer refuses: a route, FastAPI's request validation, the
router's unknown path or method), and the document describes the service as it runs: with a
token, the bearer scheme on every route but ``/health`` and their 401; without one, neither.
"""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from . import config, health, results, scan, stream
from .deps import GUARD_REFUSALS, refusals, require_token
from .web import allowed_methods, mount_kiosk

router = APIRouter(responses=GUARD_REFUSALS)
router.include_router(health.public)
for _module in (health, results, scan, config, stream):
    router.include_router(
        _module.router,
        dependencies=[Depends(require_token)],
        responses=refusals(401),
    )
router.include_router(stream.ws_router)

_VALIDATION_SCHEMAS = ("HTTPValidationError", "ValidationError")
BEARER = "HTTPBearer"  # the scheme FastAPI names after deps.bearer
MUTUAL_TLS = "mutualTLS"


def _location(loc: Any) -> str:
    return ".".join(str(part) for part in loc)


def validation_message(exc: RequestValidationError) -> str:
    """A request validation's errors in one line: ``query.limit: Input should be ...``."""
    return "; ".join(f"{_location(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in exc.errors())


def openapi_document(app: FastAPI, *, token: bool, client_certificates: bool = False) -> dict[str, Any]:
    """``/openapi.json`` as the server answers: 422s with the :class:`Error` body; the bearer
    scheme and the 401s only where a token is configured (without one, no route asks for
    credentials, so the document must not say it does); where the server requires client
    certificates (``FZASCAN_TLS_CLIENT_CA``), the ``mutualTLS`` scheme, which stands in for
    the token."""
    if app.openapi_schema is not None:
        return app.openapi_schema
    doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
    error = {"$ref": "#/components/schemas/Error"}
    for ops in doc["paths"].values():
        for op in ops.values():
            responses = op["responses"]
            if "422" in responses:
                responses["422"] = {
                    "description": "a parameter outside its declared type or bounds",
                    "content": {"application/json": {"schema": error}},
                }
            if "security" in op:  # a route behind the token
                op["security"] = [
                    *([{BEARER: []}] if token else []),
                    *([{MUTUAL_TLS: []}] if client_certificates else []),
                ]
                if not op["security"]:
                    del op["security"]
            if not token:
                responses.pop("401", None)
    components = doc.setdefault("components", {})
    for name in _VALIDATION_SCHEMAS:
        components.get("schemas", {}).pop(name, None)
    schemes = components.pop("securitySchemes", {})
    if token:
        components.setdefault("securitySchemes", {})[BEARER] = schemes[BEARER]
    if client_certificates:
        components.setdefault("securitySchemes", {})[MUTUAL_TLS] = {
            "type": "mutualTLS",
            "description": "a client certificate that FZASCAN_TLS_CLIENT_CA signed (stands in for the token)",
        }
    app.openapi_schema = doc
    return doc


def install(app: FastAPI, *, token: bool, client_certificates: bool = False) -> None:
    """The routes, the :class:`Error` bodies of every refusal and the OpenAPI document of a
    service that has a token (``token``) or none, and requires client certificates or not."""
    app.include_router(router)

    async def http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        headers = dict(exc.headers or {})
        allow = allowed_methods(request.app, request.url.path) if exc.status_code == 405 else []
        if allow:  # every method of the path, not the first route's (a path has a route per method)
            headers["Allow"] = ", ".join(allow)
        return JSONResponse({"error": str(exc.detail)}, status_code=exc.status_code, headers=headers)

    async def invalid_request(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        return JSONResponse({"error": validation_message(exc)}, status_code=422)

    app.add_exception_handler(StarletteHTTPException, http_error)
    app.add_exception_handler(RequestValidationError, invalid_request)
    app.openapi = lambda: openapi_document(  # type: ignore[method-assign]
        app, token=token, client_certificates=client_certificates
    )


__all__ = ["install", "mount_kiosk", "openapi_document", "router", "validation_message"]
