"""``fzascan serve`` in a subprocess on loopback, for the benchmarks and the tests.

A port from the OS (:func:`free_port`), the serve command and its environment
(:func:`serve_command`, :func:`serve_env`), readiness by polling ``/health`` until a
condition holds (:func:`wait_healthy`), a stop that never leaves the process behind
(:func:`stop`), all four in :func:`serve`; an app served by uvicorn in a thread of this
process (:class:`AppServer`, for a driver or settings made in the test); a websocket client
connected once the server accepts it (:func:`connect_websocket`) and the results it receives
(:func:`collect_results`); a client that never reads (:func:`stalled_client`). Everything listens and connects on 127.0.0.1 only; every wait is
bounded.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import json
import os
import socket
import ssl
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any, Self

import uvicorn
import websockets

ROOT = Path(__file__).resolve().parents[1]
LOOPBACK = "127.0.0.1"

Health = dict[str, Any]


def free_port(host: str = LOOPBACK) -> int:
    """A TCP port the OS has just given out on ``host`` (bound to port 0, then released)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def serve_command(source: Path | str, port: int, *extra: str, driver: str | None = None) -> list[str]:
    """``fzascan serve`` (this interpreter's) on loopback at ``port``, reading ``source``."""
    cmd = [sys.executable, "-m", "fzascan.cli", "serve"]
    if driver is not None:
        cmd += ["--driver", driver]
    return [*cmd, "--source", str(source), "--host", LOOPBACK, "--port", str(port), *extra]


def serve_env(journal: Path, base: Mapping[str, str] | None = None, **settings: str) -> dict[str, str]:
    """``base`` (default: this process's environment) with the journal at ``journal``, the
    checkout first on ``PYTHONPATH`` and ``settings`` (``FZASCAN_...`` names) on top."""
    env = dict(os.environ if base is None else base)
    env["FZASCAN_JOURNAL_PATH"] = str(journal)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    env.update(settings)
    return env


def get_health(port: int, timeout_s: float = 2.0, tls: ssl.SSLContext | None = None) -> Health | None:
    """``/health`` of the server at ``port`` (over HTTPS with the client context ``tls``), or
    None while it does not answer."""
    url = f"{'https' if tls is not None else 'http'}://{LOOPBACK}:{port}/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout_s, context=tls) as r:
            data: Health = json.loads(r.read())
            return data
    except (urllib.error.URLError, OSError, ValueError):
        return None


def wait_healthy(
    port: int,
    *,
    proc: subprocess.Popen[bytes] | None = None,
    ready: Callable[[Health], bool] = lambda h: True,
    timeout_s: float = 90.0,
    interval_s: float = 0.1,
    tls: ssl.SSLContext | None = None,
) -> Health:
    """Poll ``/health`` (over HTTPS with ``tls``) until ``ready`` holds for it;
    ``RuntimeError`` if ``proc`` exits first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        health = get_health(port, tls=tls)
        if health is not None and ready(health):
            return health
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode} before it was ready")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server on port {port} was not ready within {timeout_s:g} s")
        time.sleep(interval_s)


def stop(proc: subprocess.Popen[bytes], timeout_s: float = 20.0) -> None:
    """SIGTERM, then SIGKILL if it has not exited within ``timeout_s``."""
    if proc.poll() is None:
        proc.terminate()
    try:
        proc.wait(timeout_s)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout_s)


@dataclasses.dataclass
class Server:
    """A running ``fzascan serve``: its port, process and command line."""

    port: int
    proc: subprocess.Popen[bytes]
    cmd: list[str]

    @property
    def url(self) -> str:
        return f"http://{LOOPBACK}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{LOOPBACK}:{self.port}"

    def health(self) -> Health | None:
        return get_health(self.port)


def start(
    source: Path | str,
    env: Mapping[str, str],
    *extra: str,
    driver: str | None = None,
    port: int | None = None,
    log: IO[bytes] | None = None,
) -> Server:
    """``fzascan serve`` started (not waited for) at ``port`` (default: a free one); its
    output to ``log`` (default: discarded)."""
    port = free_port() if port is None else port
    cmd = serve_command(source, port, *extra, driver=driver)
    out: IO[bytes] | int = subprocess.DEVNULL if log is None else log
    err = subprocess.DEVNULL if log is None else subprocess.STDOUT
    proc = subprocess.Popen(cmd, env=dict(env), cwd=ROOT, stdout=out, stderr=err)
    return Server(port, proc, cmd)


@contextlib.contextmanager
def serve(
    source: Path | str,
    env: Mapping[str, str],
    *extra: str,
    driver: str | None = None,
    ready: Callable[[Health], bool] = lambda h: True,
    timeout_s: float = 90.0,
    log: IO[bytes] | None = None,
) -> Iterator[Server]:
    """``fzascan serve`` on loopback, yielded once ``/health`` answers and ``ready`` holds;
    stopped on the way out."""
    server = start(source, env, *extra, driver=driver, log=log)
    try:
        wait_healthy(server.port, proc=server.proc, ready=ready, timeout_s=timeout_s)
        yield server
    finally:
        stop(server.proc)


async def _collect(
    url: str, until: Callable[[list[dict[str, Any]]], bool], timeout_s: float
) -> list[dict[str, Any]]:
    got: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    async with websockets.connect(url, max_size=2**26, open_timeout=timeout_s) as ws:
        while not until(got):
            left = deadline - time.monotonic()
            if left <= 0:
                break
            try:
                got.append(json.loads(await asyncio.wait_for(ws.recv(), left)))
            except TimeoutError:
                break
    return got


def collect_results(
    port: int,
    until: Callable[[list[dict[str, Any]]], bool],
    *,
    after: int = 0,
    timeout_s: float = 60.0,
    query: str = "",
) -> list[dict[str, Any]]:
    """The results ``/ws/results?after=after`` (``query``: more, e.g. ``&token=...``) sends,
    received until ``until`` holds for them or ``timeout_s`` passes (then what came)."""
    url = f"ws://{LOOPBACK}:{port}/ws/results?after={after}{query}"
    return asyncio.run(_collect(url, until, timeout_s))


def websocket_request(port: int, path: str, extra: str = "") -> bytes:
    """The raw websocket upgrade request for ``path`` on loopback at ``port`` (a fresh key;
    ``extra``: more header lines, each ending in CRLF)."""
    key = base64.b64encode(os.urandom(16)).decode()
    return (
        f"GET {path} HTTP/1.1\r\nHost: {LOOPBACK}:{port}\r\nUpgrade: websocket\r\n"
        f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n{extra}\r\n"
    ).encode()


def stalled_client(port: int, request: bytes, rcvbuf: int = 2048) -> socket.socket:
    """A client on loopback at ``port`` that sends ``request`` and then never reads (a receive
    buffer of ``rcvbuf`` bytes, so the server's sends back up at once)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect((LOOPBACK, port))
    sock.sendall(request)
    return sock


async def connect_websocket(
    url: str, *, proc: subprocess.Popen[bytes] | None = None, timeout_s: float = 120.0, max_size: int = 2**26
) -> Any:
    """A websocket client of ``url``, connected as soon as the server accepts it (tried again
    every 20 ms); ``RuntimeError`` if ``proc`` exits first or ``timeout_s`` passes."""
    deadline = time.monotonic() + timeout_s
    while True:
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode} before accepting clients")
        try:
            return await websockets.connect(url, max_size=max_size, open_timeout=5)
        except (OSError, websockets.exceptions.InvalidHandshake, TimeoutError):
            if time.monotonic() > deadline:
                raise RuntimeError(
                    f"the server did not accept a websocket client within {timeout_s:g} s"
                ) from None
            await asyncio.sleep(0.02)


class AppServer:
    """``app`` on uvicorn in a thread of this process, on ``host`` at a port from the OS:
    started on entry (``RuntimeError`` if uvicorn has not said so within ``timeout_s``),
    asked to exit and joined on the way out. ``config``: more ``uvicorn.Config`` options;
    ``server.config`` may be changed before entry."""

    def __init__(self, app: Any, host: str = LOOPBACK, timeout_s: float = 30.0, **config: Any) -> None:
        self.host = host
        self.port = free_port(host)
        self.timeout_s = timeout_s
        options = {"log_level": "warning", **config}
        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=self.port, **options))
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    @property
    def url(self) -> str:
        return f"http://{self.host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def __enter__(self) -> Self:
        self.thread.start()
        deadline = time.monotonic() + self.timeout_s
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError("uvicorn did not start")
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(self.timeout_s)
