"""The kiosk page (``service/web/``) at ``/``: static files, mounted after every API route so
the routes take precedence. A Starlette mount, not a router route: ``include_router`` does not
carry mounts, so the app calls :func:`mount_kiosk`."""

from __future__ import annotations

from pathlib import Path

from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

WEB_DIR = Path(__file__).resolve().parents[1] / "web"


def mount_kiosk(app: FastAPI) -> None:
    app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
