"""What the running service is made of: :class:`ServiceContext`, built by the app's
lifespan and reached by the routes as ``CtxDep`` (:mod:`service.api.deps`), and the
Prometheus :class:`Metrics` it keeps.

``settings`` is the one settings object of the running service: ``PUT /config`` replaces it
with the validated change, and the routes and token checks read it from here.
"""

from __future__ import annotations

import dataclasses
from concurrent.futures import ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from fzascan.drivers.base import Driver
from fzascan.pipeline.optics import CameraModel

from .health import HealthWatch
from .results import Broadcaster, Journal
from .retention import Retention
from .settings import Settings
from .uploads import UploadPool
from .worker import Worker

if TYPE_CHECKING:
    from .exposure import ExposureLoop
    from .fleet import FleetPublisher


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
    fleet: FleetPublisher | None = None  # results to NATS JetStream (service/fleet.py)
    exposure: ExposureLoop | None = None  # the exposure loop on the capture thread (service/exposure.py)
