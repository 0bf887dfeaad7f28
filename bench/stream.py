"""Streaming fan-out under slow clients: do clients that never read slow the others?

    .venv/bin/python -m bench.stream [--clients 50] [--stalled 5] [--seconds 20] [--out DIR]

Starts ``fzascan serve`` (replay driver, the bundled recording looping as fast as it scans)
on 127.0.0.1 in a subprocess, then from this process connects websocket clients:

phase A  ``clients - stalled`` reading clients alone, for ``seconds``;
phase B  the same number of reading clients plus ``stalled`` clients that complete the
         handshake and then never read a byte (tiny receive buffers), for ``seconds``.

It reports the results per second each reading client received in both phases (median and
minimum), their ratio, and what happened to the stalled clients (closed by the server, and
when). Loopback only; every loop is bounded in time.
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import websockets

from bench.core import machine

ROOT = Path(__file__).resolve().parents[1]
RECORDING = ROOT / "service" / "samples" / "recording"


async def reader(url: str, seconds: float, start: asyncio.Event) -> int:
    count = 0
    async with websockets.connect(url, max_size=2**24) as ws:
        await start.wait()
        t_end = time.monotonic() + seconds
        while True:
            left = t_end - time.monotonic()
            if left <= 0:
                return count
            try:
                await asyncio.wait_for(ws.recv(), left)
            except TimeoutError:
                return count
            count += 1


def stalled_client(port: int, after: int) -> socket.socket:
    """A websocket client that handshakes and then never reads."""
    s = socket.socket()
    s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
    s.connect(("127.0.0.1", port))
    key = base64.b64encode(os.urandom(16)).decode()
    s.sendall(
        (
            f"GET /ws/results?after={after} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
            f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    return s


async def phase(port: int, readers: int, stalled: int, seconds: float) -> dict[str, Any]:
    last = httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).json()["last_result_id"]
    url = f"ws://127.0.0.1:{port}/ws/results?after={last}"  # live results only
    start = asyncio.Event()
    tasks = [asyncio.create_task(reader(url, seconds, start)) for _ in range(readers)]
    socks = [stalled_client(port, 0) for _ in range(stalled)]  # after=0: the whole journal, unread
    await asyncio.sleep(1.0)  # all connected
    t0 = time.monotonic()
    start.set()
    counts = await asyncio.gather(*tasks)
    elapsed = time.monotonic() - t0
    health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).json()
    for s in socks:
        s.close()
    rates = [c / elapsed for c in counts]
    return {
        "readers": readers,
        "stalled": stalled,
        "seconds": elapsed,
        "rate_median": statistics.median(rates),
        "rate_min": min(rates),
        "rate_max": max(rates),
        "client_overflows": health["client_overflows"],
        "clients_connected_at_end": health["clients"],
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="websocket fan-out with stalled clients")
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--stalled", type=int, default=5)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=Path("bench-out/stream"))
    args = parser.parse_args(argv)
    port = free_port()
    with tempfile.TemporaryDirectory() as tmp:
        env = dict(
            os.environ,
            FZASCAN_JOURNAL_PATH=str(Path(tmp) / "journal.sqlite3"),
            FZASCAN_REPLAY_FPS="0",
            FZASCAN_CLIENT_QUEUE="64",
            PYTHONPATH=str(ROOT),
        )
        cmd = [
            sys.executable,
            "-m",
            "service.cli",
            "serve",
            "--source",
            str(RECORDING),
            "--port",
            str(port),
            "--no-web",
        ]
        server = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while True:
                try:
                    if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).json()["last_result_id"] > 0:
                        break
                except httpx.HTTPError:
                    pass
                if time.monotonic() > deadline:
                    raise RuntimeError("the server did not start")
                time.sleep(0.2)
            readers = args.clients - args.stalled
            a = asyncio.run(phase(port, readers, 0, args.seconds))
            b = asyncio.run(phase(port, readers, args.stalled, args.seconds))
        finally:
            server.terminate()
            server.wait(20)
    ratio = b["rate_median"] / a["rate_median"] if a["rate_median"] else float("nan")
    print(
        f"## Websocket fan-out, {args.clients} clients ({args.stalled} never read), {args.seconds:.0f} s per phase"
    )
    print(
        "| phase | reading clients | stalled | results/s per client, median (min..max) | slow clients dropped | connected at end |"
    )
    print("|---|---|---|---|---|---|")
    for name, p in (("A", a), ("B", b)):
        print(
            f"| {name} | {p['readers']} | {p['stalled']} | {p['rate_median']:.2f} ({p['rate_min']:.2f}..{p['rate_max']:.2f}) "
            f"| {p['client_overflows']} | {p['clients_connected_at_end']} |"
        )
    print(f"\nrate with stalled clients / without: {ratio:.3f}")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(
        json.dumps({"machine": machine(), "A": a, "B": b, "ratio": ratio}, indent=1)
    )
    print(f"wrote {args.out / 'results.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
