"""The kiosk page (``service/web/``) at ``/``: static files, mounted after every API route so
the routes take precedence. A Starlette mount, not a router route: ``include_router`` does not
carry mounts, so the app calls :func:`mount_kiosk`.

A mount at ``/`` matches every path, so a request for an API route's path with a method the
route does not take (``GET /scan``, ``DELETE /config``) reaches it rather than the router's
405; :class:`KioskFiles` answers those with a 405 too. Either 405's ``Allow`` names every
method the document lists for the path (:func:`allowed_methods`), not the first route's.
"""

from __future__ import annotations

import functools
import re
from pathlib import Path
from typing import Any

from fastapi import FastAPI, HTTPException
from fastapi.staticfiles import StaticFiles
from starlette.routing import compile_path

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


@functools.cache
def _pattern(template: str) -> re.Pattern[str]:
    regex, _, _ = compile_path(template)
    return regex


def allowed_methods(app: Any, path: str) -> list[str]:
    """The methods ``/openapi.json`` lists for the operation at ``path`` (empty: no API path):
    a 405's ``Allow``, whichever routes (one per method) serve the path."""
    for template, operations in app.openapi()["paths"].items():
        if _pattern(template).match(path):
            return sorted(method.upper() for method in operations)
    return []


class KioskFiles(StaticFiles):
    """The kiosk's static files; a path an API route serves with other methods is a 405."""

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] == "http" and allowed_methods(scope["app"], scope["path"]):
            raise HTTPException(405, "Method Not Allowed")  # the app's handler adds the Allow
        await super().__call__(scope, receive, send)


def mount_kiosk(app: FastAPI) -> None:
    app.mount("/", KioskFiles(directory=WEB_DIR, html=True), name="web")
