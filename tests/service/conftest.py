"""A real uvicorn on 127.0.0.1 (an ephemeral port) serving a real app, for the service tests."""

from __future__ import annotations

import contextlib
import functools
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from fzascan.bench import harness
from fzascan.drivers.recording import RecordingWriter
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.sim import Scene, render
from fzascan.service.app import create_app, server_options
from fzascan.service.settings import Settings

PAYLOADS = [f"PAY-{i:02d}" for i in range(6)]


def make_recording(root: Path, payloads: list[str] = PAYLOADS, distances=None) -> Path:
    """A small recording: one QR code per frame, 0.2 s apart."""
    distances = distances or [200.0 + 20 * i for i in range(len(payloads))]
    with RecordingWriter(root, PRESETS["paper-sim"]) as w:
        for i, (payload, z) in enumerate(zip(payloads, distances, strict=True)):
            scene = Scene.from_dict(
                {
                    "camera": "paper-sim",
                    "objects": [
                        {
                            "kind": "qr",
                            "payload": payload,
                            "version": 2,
                            "ecc": "M",
                            "side_mm": 200,
                            "distance_mm": z,
                        }
                    ],
                    "effects": [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}],
                    "seed": i,
                }
            )
            frame, truth = render(scene)
            w.add(frame, 0.2 * i, {"distance_mm": z, "codes": truth["codes"]})
    return root


@functools.lru_cache(maxsize=1)
def _cached_recording(tmp_root: str) -> Path:
    return make_recording(Path(tmp_root) / "rec")


@pytest.fixture(scope="session")
def recording(tmp_path_factory) -> Path:
    return _cached_recording(str(tmp_path_factory.mktemp("recording")))


class LiveServer(harness.AppServer):
    """``app`` on uvicorn in a thread (:class:`fzascan.bench.harness.AppServer`), with the
    sans-I/O websocket implementation and a 2 s graceful shutdown."""

    def __init__(self, app, host: str = "127.0.0.1") -> None:
        super().__init__(app, host, timeout_s=20.0, ws="websockets-sansio", timeout_graceful_shutdown=2)


@contextlib.contextmanager
def live(settings: Settings, driver=None) -> Iterator[LiveServer]:
    with LiveServer(create_app(settings, driver)) as server:
        yield server


@contextlib.contextmanager
def live_server(settings: Settings, driver=None) -> Iterator[LiveServer]:
    """Like :func:`live`, with uvicorn bounded as ``fzascan serve`` bounds it."""
    server = LiveServer(create_app(settings, driver))
    for name, value in server_options(settings).items():
        setattr(server.server.config, name, value)
    with server:
        yield server


def settings_for(recording: Path, tmp_path: Path, **kw) -> Settings:
    base = {
        "driver": "replay",
        "source": recording,
        "journal_path": tmp_path / "journal.sqlite3",
        "replay_loop": False,
        # the upload pool made on first use: a service started for anything but uploads pays
        # for no warm-up (tests/service/test_uploads_pool.py starts it with the service)
        "upload_prestart": False,
    }
    base.update(kw)
    return Settings(**base)


def wait_for(predicate, timeout: float = 30.0, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError("condition not met in time")


def health(server: LiveServer) -> dict:
    return httpx.get(server.url + "/health", timeout=10).json()
