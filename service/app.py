"""The FastAPI application: ``create_app(settings, driver)``.

The lifespan owns the driver and the worker: it opens the driver, starts acquisition and the
worker, and on shutdown stops both and closes the journal. Startup goes through one
``AsyncExitStack``: whatever was opened before a failure is closed again, last first. Everything lives on
``app.state.ctx`` (:class:`~service.context.ServiceContext`), which the routes reach through
typed dependencies (``CtxDep``, ``SettingsDep``: :mod:`service.api.deps`); the routes are the
routers of :mod:`service.api`, included here once.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import signal
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fastapi import FastAPI

from fzascan.drivers.base import Driver
from fzascan.drivers.factory import make_driver, resolve_camera

from . import api
from .context import Metrics, ServiceContext
from .exposure import ExposureLoop
from .health import HealthWatch, LimitsCollector
from .results import Broadcaster, Journal, RepeatTracker, load_payload_key, set_payload_key
from .retention import Retention
from .security import HostOriginGuard, default_hosts, install_log_scrubber
from .settings import Settings
from .tls import ServerTls, on_sighup, plain_beyond_loopback
from .uploads import UploadPool
from .worker import Worker, WorkerOptions

log = logging.getLogger("fzascan.service")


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


def create_app(settings: Settings, driver: Driver | None = None, tls: ServerTls | None = None) -> FastAPI:
    """Build the app; ``driver`` overrides the one the settings name (tests, embedding).
    ``tls`` is the TLS the server serves with (``fzascan serve`` builds it from the settings):
    the lifespan reloads it on SIGHUP and ``/health`` lists its problems; without it, a bind
    beyond loopback is warned about and listed as a problem (plain HTTP)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_scrubber()  # after uvicorn has configured its loggers
        async with contextlib.AsyncExitStack() as stack:
            # every resource is registered on the stack as soon as it is opened, so a failure
            # at any later step of startup closes what was opened before it (last first), and
            # shutdown closes all of it in the same order: clients' pools, the worker (before
            # the driver and the journal it uses), the fleet publisher, retention, the driver,
            # the journal
            stack.callback(log.info, "stopped")
            drv = driver if driver is not None else make_driver(settings.driver_spec())
            stack.callback(drv.close)  # also a driver whose open failed part-way
            camera = resolve_camera(drv, settings.camera)
            journal = Journal(settings.journal_path)
            stack.callback(journal.close)
            # logs name payloads by an HMAC under this installation's key (beside the journal),
            # and the repeat state comes back from the journal: a restart never calls a code
            # seen within the window new
            set_payload_key(load_payload_key(settings.journal_path))
            repeats = RepeatTracker.from_journal(journal, settings.repeat_window_s)
            retention = Retention(
                journal,
                max_age_days=settings.retention_days,
                max_mb=settings.retention_max_mb,
                interval_s=settings.retention_interval_s,
            )
            loop = asyncio.get_running_loop()
            broadcaster = Broadcaster(loop, settings.client_queue)
            metrics = Metrics.create()
            fleet = None  # results to NATS JetStream, read from the journal (service/fleet.py)
            if settings.nats_url is not None:
                from .fleet import FleetConfig, FleetPublisher

                fleet = FleetPublisher(journal, FleetConfig.from_settings(settings, drv.camera_id))
                fleet.register_metrics(metrics.registry)

            def publish(record: dict[str, Any]) -> None:
                metrics.results.inc()
                for code in record.get("codes", []):
                    metrics.codes.labels(new=str(bool(code.get("new"))).lower()).inc()
                total = record.get("timings_ms", {}).get("total")
                if total is not None:
                    metrics.scan_seconds.observe(total / 1000.0)
                broadcaster.publish(record)
                flicker = record.get("quality", {}).get("flicker")
                if exposure is not None and flicker is not None:
                    exposure.flicker_seen(flicker.get("mains_hz"))  # anti-flicker where the mains is "auto"
                if fleet is not None:
                    fleet.notify()  # never waits: the publisher reads the journal itself

            drv.open()
            # the exposure follows the light where the camera can be re-exposed (not a replay);
            # in the manual and camera modes the loop only meters
            can_expose = "exposure_us" in drv.supported_controls()
            exposure = ExposureLoop(settings.exposure_config(), drv) if can_expose else None
            worker = Worker(
                driver=drv,
                camera=camera,
                scan_options=settings.scan_options(),
                live_options=settings.live_options(),
                worker_options=WorkerOptions.from_settings(settings),
                journal=journal,
                publish=publish,
                repeats=repeats,
                frame_hooks=() if exposure is None else (exposure,),
            )
            retention.start()
            stack.callback(retention.stop)
            if fleet is not None:
                fleet.start()
                stack.callback(fleet.stop)
            # a hung driver read or scan must not hold shutdown; a stop before the start (or
            # after one that failed part-way) only restores what the start changed
            stack.callback(worker.stop, settings.shutdown_timeout_s)
            worker.start()
            journal_pool = ThreadPoolExecutor(settings.journal_threads, thread_name_prefix="fzascan-journal")
            stack.callback(journal_pool.shutdown, wait=False, cancel_futures=True)
            uploads = UploadPool(
                settings.upload_workers,
                queue=settings.upload_queue,
                timeout_s=settings.upload_timeout_s,
                live=worker.state,
            )
            stack.callback(uploads.close)
            if settings.upload_prestart:  # warmed in the background; /health says starting till then
                uploads.start(camera, settings.scan_options())
            health = HealthWatch(
                settings.health_stale_s, settings.health_window_s, settings.health_error_burst
            )
            plain = plain_beyond_loopback(settings) if tls is None else None
            if plain is not None:
                log.warning("%s", plain)
                health.checks.append(lambda worker, now: plain)
            if tls is None and on_sighup(loop, lambda: log.info("SIGHUP: no TLS files to read again")):
                # `systemctl reload` (the unit's ExecReload) must not end a service without TLS
                stack.callback(loop.remove_signal_handler, signal.SIGHUP)
            if tls is not None:
                health.checks.append(lambda worker, now: tls.problem())
                if tls.listen_for_reload(loop):
                    stack.callback(loop.remove_signal_handler, signal.SIGHUP)
                log.info(
                    "TLS with %s%s",
                    tls.info.describe(),
                    "; client certificates required" if tls.client_ca is not None else "",
                )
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
                health,
                retention,
                fleet,
                exposure,
            )
            metrics.registry.register(LimitsCollector(app.state.ctx))
            worker.register_metrics(metrics.registry)
            if exposure is not None:
                exposure.register_metrics(metrics.registry)
            log.info(
                "serving %s with camera %s, journal %s", drv.camera_id, camera.name, settings.journal_path
            )
            yield

    app = ServiceApp(title="fzascan", version="0.1.0", lifespan=lifespan)

    # the routes, their Error bodies, and /openapi.json with the credentials this service asks for
    api.install(app, token=settings.token is not None, client_certificates=settings.tls_client_ca is not None)

    app.add_middleware(
        HostOriginGuard,
        hosts=settings.allowed_hosts or default_hosts(settings.host),
        origins=settings.allowed_origins,
    )
    if settings.web:
        api.mount_kiosk(app)  # after the routes, which take precedence
    return app
