"""The FastAPI application: ``create_app(settings, driver)``.

The lifespan owns the driver and the worker: it opens the driver, starts acquisition and the
worker, and on shutdown stops both and closes the journal. Everything lives on
``app.state.ctx`` (:class:`ServiceContext`), which the routes reach through dependencies.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

from fastapi import Depends, FastAPI, HTTPException, Request, WebSocket
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from drivers.base import Driver
from pipeline.optics import CameraModel, get_camera

from .health import HealthWatch, LimitsCollector
from .results import Broadcaster, Journal, RepeatTracker, load_payload_key, set_payload_key
from .retention import Retention
from .security import (
    SUBPROTOCOL,
    HostOriginGuard,
    default_hosts,
    install_log_scrubber,
    same_secret,
    subprotocol_token,
)
from .settings import Settings
from .uploads import UploadPool
from .worker import Worker

log = logging.getLogger("fzascan.service")
WEB_DIR = Path(__file__).with_name("web")


@dataclasses.dataclass
class Metrics:
    registry: CollectorRegistry
    results: Counter
    codes: Counter
    scan_seconds: Histogram
    clients: Gauge
    dropped: Gauge
    driver_fps: Gauge
    driver_buffers: Gauge

    def observe_driver(self, stats: dict[str, Any]) -> None:
        """The driver's rate and its stream counters (``DriverStats.to_dict()``) at scrape time."""
        self.driver_fps.set(stats["fps"])
        for outcome in ("completed", "incomplete", "failed", "underruns", "starved"):
            self.driver_buffers.labels(outcome=outcome).set(stats.get(outcome, 0))

    @classmethod
    def create(cls) -> Metrics:
        r = CollectorRegistry()
        return cls(
            registry=r,
            results=Counter("fzascan_results", "Scan results journaled", registry=r),
            codes=Counter("fzascan_codes", "QR codes decoded", ["new"], registry=r),
            scan_seconds=Histogram(
                "fzascan_scan_seconds",
                "Time per scan",
                buckets=(0.05, 0.1, 0.2, 0.3, 0.5, 1, 2, 5),
                registry=r,
            ),
            clients=Gauge("fzascan_stream_clients", "Connected streaming clients", registry=r),
            dropped=Gauge("fzascan_frames_dropped", "Frames replaced before they were scanned", registry=r),
            driver_fps=Gauge("fzascan_driver_fps", "Frames per second delivered by the driver", registry=r),
            driver_buffers=Gauge(
                "fzascan_driver_buffers",
                "Camera stream buffers since start, by outcome (non-completed ones are dropped)",
                ["outcome"],
                registry=r,
            ),
        )


@dataclasses.dataclass
class ServiceContext:
    settings: Settings
    driver: Driver
    camera: CameraModel
    journal: Journal
    worker: Worker
    broadcaster: Broadcaster
    metrics: Metrics
    uploads: UploadPool
    journal_pool: ThreadPoolExecutor  # journal reads for clients: not asyncio's default pool
    health: HealthWatch
    retention: Retention


class ServiceApp(FastAPI):
    """FastAPI that puts the connection's asyncio transport in the ASGI scope
    (``fzascan.transport``), so a route can abort a connection whose peer stopped reading: a
    graceful close waits for the peer to drain the buffer first. Uvicorn's ``send`` is a
    method of the object that owns the transport (its HTTP cycle or websocket protocol); this
    runs before any middleware wraps it. Other servers leave it unset."""

    async def __call__(self, scope: Any, receive: Any, send: Any) -> None:
        if scope["type"] in ("http", "websocket"):
            transport = getattr(getattr(send, "__self__", None), "transport", None)
            if transport is not None and hasattr(transport, "abort"):
                scope["fzascan.transport"] = transport
        await super().__call__(scope, receive, send)


def server_options(settings: Settings) -> dict[str, Any]:
    """Keyword arguments for ``uvicorn.Config``/``uvicorn.run`` that bound the server itself."""
    return {
        "limit_concurrency": settings.max_connections,
        "timeout_graceful_shutdown": 5,
        "ws": "websockets-sansio",
    }


def make_driver(settings: Settings) -> Driver:
    """The driver the settings name."""
    if settings.driver == "replay":
        from drivers.replay import ReplayDriver

        assert settings.source is not None
        return ReplayDriver(settings.source, fps=settings.replay_fps, loop=settings.replay_loop)
    if settings.driver == "sim":
        from drivers.sim import SimDriver
        from pipeline.sim import Scene

        assert settings.source is not None
        scene = Scene.from_dict(json.loads(Path(settings.source).read_text()))
        return SimDriver(scene, fps=settings.replay_fps or 2.0)
    if settings.driver == "aravis":
        from drivers.aravis import AravisDriver

        binning = settings.sensor_binning
        return AravisDriver(
            settings.device,
            buffers=settings.stream_buffers,
            serial=settings.camera_serial,
            pixel_format=settings.pixel_format,
            roi=settings.roi,
            binning=None if binning is None else (binning, binning),
            frame_rate=settings.frame_rate,
            exposure_us=settings.exposure_us,
            gain_db=settings.gain_db,
            throughput_limit_bps=settings.throughput_limit_bps,
            link_policy=settings.link_policy,
        )
    from drivers.v4l2 import V4L2Driver

    if settings.pixel_format is None:
        return V4L2Driver(settings.device or "/dev/video0")
    return V4L2Driver(settings.device or "/dev/video0", pixel_format=settings.pixel_format)


def resolve_camera(settings: Settings, driver: Driver) -> CameraModel:
    """The camera model: the setting if given, else the recording's, else the DFM preset."""
    if settings.camera:
        path = Path(settings.camera)
        if path.suffix == ".json" and path.exists():
            return get_camera(json.loads(path.read_text()))
        return get_camera(settings.camera)
    camera = driver.camera
    return camera if isinstance(camera, CameraModel) else get_camera("dfm37ux178")


def create_app(settings: Settings, driver: Driver | None = None) -> FastAPI:
    """Build the app; ``driver`` overrides the one the settings name (tests, embedding)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_scrubber()  # after uvicorn has configured its loggers
        drv = driver if driver is not None else make_driver(settings)
        camera = resolve_camera(settings, drv)
        journal = Journal(settings.journal_path)
        # logs name payloads by an HMAC under this installation's key (beside the journal), and
        # the repeat state comes back from the journal: a restart never calls a code seen
        # within the window new
        set_payload_key(load_payload_key(settings.journal_path))
        repeats = RepeatTracker.from_journal(journal, settings.repeat_window_s)
        retention = Retention(
            journal, settings.retention_days, settings.retention_max_mb, settings.retention_interval_s
        )
        loop = asyncio.get_running_loop()
        broadcaster = Broadcaster(loop, settings.client_queue)
        metrics = Metrics.create()
        fleet = None  # results to NATS JetStream, read from the journal (service/fleet.py)
        if settings.nats_url is not None:
            from .fleet import FleetConfig, FleetPublisher

            fleet = FleetPublisher(journal, FleetConfig.from_settings(settings, drv.camera_id))
            fleet.register_metrics(metrics.registry)
        app.state.fleet = fleet

        def publish(record: dict[str, Any]) -> None:
            metrics.results.inc()
            for code in record.get("codes", []):
                metrics.codes.labels(new=str(bool(code.get("new"))).lower()).inc()
            total = record.get("timings_ms", {}).get("total")
            if total is not None:
                metrics.scan_seconds.observe(total / 1000.0)
            broadcaster.publish(record)
            if fleet is not None:
                fleet.notify()  # never waits: the publisher reads the journal itself

        drv.open()
        worker = Worker(
            drv,
            camera,
            settings.scan_options(),
            journal,
            publish,
            repeat_window_s=settings.repeat_window_s,
            log_payloads=settings.log_payloads,
            read_timeout_s=settings.read_timeout_s,
            accumulate_frames=settings.accumulate_frames,
            motion_threshold=settings.motion_threshold,
            lossless=settings.driver == "replay" and settings.replay_lossless,
            scan_workers=settings.scan_workers,
            zone_mm=settings.zone_mm,
            live=settings.live_options(),
            repeats=repeats,
        )
        uploads = UploadPool(settings.upload_workers, settings.upload_queue, settings.upload_timeout_s)
        journal_pool = ThreadPoolExecutor(settings.journal_threads, thread_name_prefix="fzascan-journal")
        app.state.ctx = ServiceContext(
            settings,
            drv,
            camera,
            journal,
            worker,
            broadcaster,
            metrics,
            uploads,
            journal_pool,
            HealthWatch(settings.health_stale_s, settings.health_window_s, settings.health_error_burst),
            retention,
        )
        metrics.registry.register(LimitsCollector(app.state.ctx))
        if fleet is not None:
            fleet.start()
        worker.start()
        retention.start()
        log.info("serving %s with camera %s, journal %s", drv.camera_id, camera.name, settings.journal_path)
        try:
            yield
        finally:
            uploads.close()
            journal_pool.shutdown(wait=False, cancel_futures=True)
            worker.stop(settings.shutdown_timeout_s)  # a hung driver read or scan must not hold shutdown
            if fleet is not None:
                fleet.stop()
            retention.stop()
            drv.close()
            journal.close()
            log.info("stopped")

    app = ServiceApp(title="fzascan", version="0.1.0", lifespan=lifespan)

    async def authorise(request: Request) -> None:
        token = settings.token
        if token is None:
            return
        header = request.headers.get("authorization", "")
        if not same_secret(header, f"Bearer {token.get_secret_value()}"):
            raise HTTPException(status_code=401, detail="missing or wrong bearer token")

    async def authorise_ws(websocket: WebSocket) -> bool:
        """Token from ``Authorization``, the ``fzascan.bearer.`` subprotocol (browsers) or, for
        old clients, ``?token=`` (scrubbed from the logs); the subprotocol to answer with."""
        offered = [p.strip() for p in websocket.headers.get("sec-websocket-protocol", "").split(",")]
        websocket.state.subprotocol = SUBPROTOCOL if SUBPROTOCOL in offered else None
        token = settings.token
        if token is None:
            return True
        expected = token.get_secret_value()
        header = websocket.headers.get("authorization", "")
        offered_token = subprotocol_token(offered)
        query = websocket.query_params.get("token")
        return (
            same_secret(header, f"Bearer {expected}")
            or (offered_token is not None and same_secret(offered_token, expected))
            or (query is not None and same_secret(query, expected))
        )

    from . import routes

    app.include_router(routes.public)
    app.include_router(routes.api, dependencies=[Depends(authorise)])
    app.state.authorise_ws = authorise_ws
    app.add_api_websocket_route("/ws/results", routes.ws_results)

    @app.exception_handler(HTTPException)
    async def http_error(request: Request, exc: HTTPException) -> JSONResponse:
        return JSONResponse({"error": exc.detail}, status_code=exc.status_code, headers=exc.headers)

    app.add_middleware(
        HostOriginGuard,
        hosts=settings.allowed_hosts or default_hosts(settings.host),
        origins=settings.allowed_origins,
    )
    if settings.web:
        app.mount("/", StaticFiles(directory=WEB_DIR, html=True), name="web")
    return app
