"""The live service under hostile or careless clients, and streaming fan-out.

    .venv/bin/python -m fzascan.bench.stream [--protocol fanout|bombs|flood|stalled|soak|hardening]
                                     [--clients 50] [--stalled 5] [--seconds 20] [--out DIR]

``fanout`` (the default) is described below. ``hardening`` runs ``bombs``, ``flood`` and
``stalled``:

bombs    each decompression bomb and malformed body of :func:`bombs` posted 5 times: status, median
         time to refuse, and the server's peak resident memory while refusing it (its
         ``VmHWM`` reset through ``/proc/PID/clear_refs`` before each bomb; children included).
flood    ``--flooders`` clients post camera-size frames back to back for ``--seconds``, while
         ``/health`` is polled every 50 ms and a new websocket (live) and SSE (catch-up)
         stream is opened every 2 s: /health p50/p99, each new stream's time to its first
         result, upload outcomes (200 / 503), live results/s before and during the flood.
stalled  websocket and SSE clients that ask for a 24 MB backlog and never read: how long until
         the server has dropped each (subscriber gone, connection closed).
soak     ``--seconds`` (600 for the published figure) of 10 reading websocket clients plus an
         upload every 2 s: the server's resident memory (with children) every 10 s.

Starts ``fzascan serve`` (replay driver, the bundled recording looping as fast as it scans)
on 127.0.0.1 in a subprocess (:mod:`fzascan.bench.harness`), then from this process connects
websocket clients:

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
import contextlib
import json
import socket
import statistics
import struct
import subprocess
import tempfile
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import websockets

from fzascan.bench import harness
from fzascan.bench.common import machine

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
    return harness.stalled_client(port, harness.websocket_request(port, f"/ws/results?after={after}"))


async def phase(port: int, *, readers: int, stalled: int, seconds: float) -> dict[str, Any]:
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


def fanout(args: argparse.Namespace) -> int:
    with tempfile.TemporaryDirectory() as tmp, serve(Path(tmp)) as (port, _server):
        readers = args.clients - args.stalled
        a = asyncio.run(phase(port, readers=readers, stalled=0, seconds=args.seconds))
        b = asyncio.run(phase(port, readers=readers, stalled=args.stalled, seconds=args.seconds))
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


# -- a server in a subprocess ---------------------------------------------------------------
@contextlib.contextmanager
def serve(tmp: Path, **env_extra: str) -> Iterator[tuple[int, subprocess.Popen[bytes]]]:
    """``fzascan serve`` on the bundled recording (looping as fast as it scans), port and
    process, once it has journaled a first result."""
    env = harness.serve_env(tmp / "journal.sqlite3", FZASCAN_REPLAY_FPS="0", FZASCAN_CLIENT_QUEUE="64")
    env.update(env_extra)

    def ready(health: harness.Health) -> bool:
        return bool(health["last_result_id"] > 0)

    with harness.serve(RECORDING, env, "--no-web", ready=ready) as server:
        yield server.port, server.proc


def _tree(pid: int) -> list[int]:
    out = [pid]
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(OSError):
            for child in (task / "children").read_text().split():
                out += _tree(int(child))
    return out


def _status_kb(pid: int, field: str) -> int:
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    return 0


def rss_mb(pid: int) -> float:
    """Resident memory of the process and its children (the upload pool), MB."""
    return sum(_status_kb(p, "VmRSS") for p in _tree(pid)) / 1024


def reset_peaks(pid: int) -> None:
    for p in _tree(pid):
        with contextlib.suppress(OSError):
            Path(f"/proc/{p}/clear_refs").write_text("5")  # resets VmHWM to the current RSS


def peak_mb(pid: int) -> float:
    return sum(_status_kb(p, "VmHWM") for p in _tree(pid)) / 1024


# -- bombs ---------------------------------------------------------------------------------
def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def _ihdr(width: int, height: int) -> bytes:
    return _chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0))


def _zero_idat(width: int, rows: int) -> bytes:
    comp = zlib.compressobj(9)
    row = b"\x00" * (width + 1)
    return _chunk(b"IDAT", b"".join(comp.compress(row) for _ in range(rows)) + comp.flush())


def _tiff(pages: list[tuple[int, int]]) -> bytes:
    out = bytearray(b"II*\x00" + struct.pack("<I", 8))
    size = 2 + 9 * 12 + 4
    strip = 8 + size * len(pages)
    for i, (rows, cols) in enumerate(pages):
        nxt = 8 + size * (i + 1) if i + 1 < len(pages) else 0
        tags = [(256, 4, cols), (257, 4, rows), (258, 3, 8), (259, 3, 1), (262, 3, 1), (273, 4, strip)]
        tags += [(277, 3, 1), (278, 4, rows), (279, 4, rows * cols)]
        out += struct.pack("<H", len(tags))
        for tag, kind, value in tags:
            packed = struct.pack("<H", value) + b"\x00\x00" if kind == 3 else struct.pack("<I", value)
            out += struct.pack("<HHI", tag, kind, 1) + packed
        out += struct.pack("<I", nxt)
    return bytes(out) + b"\x00" * 64


def bombs() -> dict[str, tuple[str, str, bytes]]:
    """name -> (method and path, content type, body)."""
    sig = b"\x89PNG\r\n\x1a\n"
    iend = _chunk(b"IEND", b"")
    npy_header = "{'descr': '<u2', 'fortran_order': False, 'shape': (4096, 4096), }"
    npy_header += " " * (-(len(npy_header) + 11) % 64) + "\n"
    return {
        "PNG, a chunk before IHDR, 1 x 60 000 000": (
            "POST /scan",
            "image/png",
            sig + _chunk(b"tEXt", b"k\x00v") + _ihdr(1, 60_000_000) + _zero_idat(1, 1000) + iend,
        ),
        "PNG, a second IHDR of 1 x 60 000 000": (
            "POST /scan",
            "image/png",
            sig + _ihdr(64, 64) + _ihdr(1, 60_000_000) + _zero_idat(1, 10) + iend,
        ),
        "PNG 8192 x 8192 of zeros": (
            "POST /scan",
            "image/png",
            sig + _ihdr(8192, 8192) + _zero_idat(8192, 8192) + iend,
        ),
        "TIFF declaring 20000 x 20000": ("POST /scan", "image/tiff", _tiff([(20000, 20000)])),
        "TIFF, 20000 x 20000 as a second page": (
            "POST /scan",
            "image/tiff",
            _tiff([(64, 64), (20000, 20000)]),
        ),
        ".npy 4096 x 4096 (header only)": (
            "POST /scan",
            "application/x-npy",
            b"\x93NUMPY\x01\x00" + struct.pack("<H", len(npy_header)) + npy_header.encode(),
        ),
        "PUT /config, 100 000-deep JSON": (
            "PUT /config",
            "application/json",
            b"[" * 100_000 + b"]" * 100_000,
        ),
        "PUT /config, 5000-deep JSON (within the size bound)": (
            "PUT /config",
            "application/json",
            b'{"focus": ' + b"[" * 5000 + b"]" * 5000 + b"}",
        ),
        "PUT /config, z_max_mm = 1e5": ("PUT /config", "application/json", b'{"z_max_mm": 1e5}'),
    }


def run_bombs(tmp: Path, repeats: int = 5) -> list[dict[str, Any]]:
    rows = []
    # the recording played once: the live worker is idle, so memory moves only for the bombs
    with serve(tmp, FZASCAN_REPLAY_LOOP="false") as (port, server), httpx.Client(timeout=120) as client:
        deadline = time.monotonic() + 120
        while client.get(f"http://127.0.0.1:{port}/health").json()["worker"]["state"] != "ended":
            if time.monotonic() > deadline:
                raise RuntimeError("the recording did not end")
            time.sleep(0.2)
        for _ in range(3):  # first requests allocate the server's own buffers: not a bomb's doing
            client.post(
                f"http://127.0.0.1:{port}/scan", content=b"warm-up", headers={"content-type": "image/png"}
            )
            client.put(
                f"http://127.0.0.1:{port}/config", content=b"{}", headers={"content-type": "application/json"}
            )
        for name, (what, ctype, body) in bombs().items():
            method, path = what.split()
            times, statuses, peaks = [], set(), []
            for _ in range(repeats):
                before = rss_mb(server.pid)
                reset_peaks(server.pid)
                t0 = time.perf_counter()
                r = client.request(
                    method, f"http://127.0.0.1:{port}{path}", content=body, headers={"content-type": ctype}
                )
                times.append(time.perf_counter() - t0)
                statuses.add(r.status_code)
                peaks.append(peak_mb(server.pid) - before)
            rows.append(
                {
                    "bomb": name,
                    "bytes": len(body),
                    "status": sorted(statuses),
                    "refuse_ms_median": 1000 * statistics.median(times),
                    "peak_rss_growth_mb_max": max(peaks),
                    "server_rss_mb": rss_mb(server.pid),
                }
            )
    return rows


# -- flood ---------------------------------------------------------------------------------
def _flooder(port: int, *, body: bytes, stop: threading.Event, outcomes: dict[int, int]) -> None:
    with httpx.Client(timeout=120) as client:
        while not stop.is_set():
            try:
                r = client.post(
                    f"http://127.0.0.1:{port}/scan", content=body, headers={"content-type": "image/png"}
                )
                outcomes[r.status_code] = outcomes.get(r.status_code, 0) + 1
                if r.status_code == 503:
                    time.sleep(0.05)  # a client that honours nothing but does not spin either
            except httpx.HTTPError:
                outcomes[-1] = outcomes.get(-1, 0) + 1


async def _first_ws(port: int, after: int) -> float:
    t0 = time.monotonic()
    async with websockets.connect(f"ws://127.0.0.1:{port}/ws/results?after={after}", max_size=2**24) as ws:
        await asyncio.wait_for(ws.recv(), 60)
    return time.monotonic() - t0


def _first_sse(port: int, after: int) -> float:
    t0 = time.monotonic()
    with httpx.stream("GET", f"http://127.0.0.1:{port}/events?after={after}", timeout=60) as r:
        for line in r.iter_lines():
            if line.startswith("data: "):
                break
    return time.monotonic() - t0


def _live_rate(port: int, seconds: float) -> float:
    last = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["last_result_id"]
    time.sleep(seconds)
    now = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["last_result_id"]
    return (now - last) / seconds


def _pct(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, int(q * len(ordered)))] if ordered else float("nan")


def run_flood(tmp: Path, flooders: int, seconds: float) -> dict[str, Any]:
    body = (RECORDING / "000002.png").read_bytes()
    with serve(tmp) as (port, server):
        rate_before = _live_rate(port, min(10.0, seconds))
        stop, outcomes = threading.Event(), dict[int, int]()
        threads = [
            threading.Thread(
                target=_flooder, args=(port,), kwargs={"body": body, "stop": stop, "outcomes": outcomes}
            )
            for _ in range(flooders)
        ]
        for t in threads:
            t.start()
        time.sleep(1.0)
        health_ms: list[float] = []
        ws_first: list[float] = []
        sse_first: list[float] = []
        rss: list[float] = []
        t_end = time.monotonic() + seconds
        start_id = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["last_result_id"]
        next_stream = time.monotonic()
        with httpx.Client(timeout=30) as client:
            while time.monotonic() < t_end:
                t0 = time.perf_counter()
                h = client.get(f"http://127.0.0.1:{port}/health").json()
                health_ms.append(1000 * (time.perf_counter() - t0))
                if time.monotonic() >= next_stream:
                    last = h["last_result_id"]
                    ws_first.append(asyncio.run(_first_ws(port, last)))  # the next live result
                    sse_first.append(_first_sse(port, max(0, last - 1)))  # one from the journal
                    rss.append(rss_mb(server.pid))
                    next_stream = time.monotonic() + 2.0
                time.sleep(0.05)
        end_id = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["last_result_id"]
        stop.set()
        for t in threads:
            t.join(180)
    return {
        "flooders": flooders,
        "seconds": seconds,
        "uploads": {str(k): v for k, v in sorted(outcomes.items())},
        "health_ms_p50": _pct(health_ms, 0.5),
        "health_ms_p99": _pct(health_ms, 0.99),
        "health_ms_max": max(health_ms),
        "health_polls": len(health_ms),
        "ws_first_live_s_median": statistics.median(ws_first),
        "ws_first_live_s_max": max(ws_first),
        "sse_first_s_median": statistics.median(sse_first),
        "sse_first_s_max": max(sse_first),
        "live_results_per_s_before": rate_before,
        "live_results_per_s_during": (end_id - start_id) / seconds,
        "server_rss_mb_max": max(rss),
    }


# -- stalled clients -----------------------------------------------------------------------
def run_stalled(tmp: Path, n: int = 3) -> dict[str, Any]:
    from fzascan.service.results import Journal

    journal = Journal(tmp / "journal.sqlite3")  # a 24 MB backlog: fills any socket buffer
    for i in range(400):
        journal.append({"codes": [], "distance_mm": 200.0 + i, "pad": "x" * 60_000})
    journal.close()
    out: dict[str, Any] = {}
    with serve(tmp) as (port, _server):
        for kind in ("websocket", "sse"):
            base = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["clients"]
            socks, t0 = [], time.monotonic()
            for _ in range(n):
                if kind == "websocket":
                    socks.append(stalled_client(port, 0))
                else:
                    request = f"GET /events?after=0 HTTP/1.1\r\nHost: {harness.LOOPBACK}:{port}\r\n\r\n"
                    socks.append(harness.stalled_client(port, request.encode()))
            seen_all = False
            dropped_s = None
            while time.monotonic() - t0 < 60:
                clients = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["clients"]
                seen_all = seen_all or clients >= base + n
                if seen_all and clients <= base:
                    dropped_s = time.monotonic() - t0
                    break
                time.sleep(0.05)
            closed = 0
            for s in socks:  # a dropped connection reads its buffered bytes, then EOF or a reset
                s.settimeout(12.0)  # past uvicorn's own 10 s close timer for a graceful close
                try:
                    while s.recv(1 << 20):
                        pass
                    closed += 1
                except ConnectionResetError:
                    closed += 1
                except TimeoutError:
                    pass
                s.close()
            out[kind] = {"clients": n, "all_dropped_after_s": dropped_s, "connections_closed": closed}
    return out


# -- soak ----------------------------------------------------------------------------------
def run_soak(tmp: Path, seconds: float, readers: int = 10) -> dict[str, Any]:
    body = (RECORDING / "000002.png").read_bytes()
    samples: list[tuple[float, float]] = []
    with serve(tmp) as (port, server):
        stop = threading.Event()

        def uploads() -> None:
            with httpx.Client(timeout=120) as client:
                while not stop.wait(2.0):
                    with contextlib.suppress(httpx.HTTPError):
                        client.post(
                            f"http://127.0.0.1:{port}/scan",
                            content=body,
                            headers={"content-type": "image/png"},
                        )

        async def clients() -> list[int]:
            started = asyncio.Event()
            started.set()
            last = httpx.get(f"http://127.0.0.1:{port}/health", timeout=10).json()["last_result_id"]
            url = f"ws://127.0.0.1:{port}/ws/results?after={last}"
            return await asyncio.gather(*(reader(url, seconds, started) for _ in range(readers)))

        def sample() -> None:
            t0 = time.monotonic()
            while not stop.wait(10.0):
                samples.append((time.monotonic() - t0, rss_mb(server.pid)))

        threads = [threading.Thread(target=uploads), threading.Thread(target=sample)]
        for t in threads:
            t.start()
        counts = asyncio.run(clients())
        stop.set()
        for t in threads:
            t.join(180)
    mbs = [m for _, m in samples]
    return {
        "seconds": seconds,
        "readers": readers,
        "results_per_reader_min": min(counts),
        "rss_mb_first": mbs[0] if mbs else None,
        "rss_mb_last": mbs[-1] if mbs else None,
        "rss_mb_max": max(mbs) if mbs else None,
        "samples": samples,
    }


def print_hardening(report: dict[str, Any]) -> None:
    if "bombs" in report:
        print("## Bombs and malformed bodies (each posted 5 times)")
        print("| body | bytes | status | time to refuse, median ms | peak RSS growth, MB |")
        print("|---|---|---|---|---|")
        for r in report["bombs"]:
            print(
                f"| {r['bomb']} | {r['bytes']} | {'/'.join(map(str, r['status']))} | {r['refuse_ms_median']:.1f} "
                f"| {r['peak_rss_growth_mb_max']:.1f} |"
            )
    if "flood" in report:
        f = report["flood"]
        print(
            f"\n## A flood of uploads: {f['flooders']} clients posting 512 x 512 frames for {f['seconds']:.0f} s"
        )
        print("| quantity | value |\n|---|---|")
        print(f"| uploads (status: count) | {f['uploads']} |")
        print(
            f"| /health p50 / p99 / max ms ({f['health_polls']} polls) | {f['health_ms_p50']:.1f} / {f['health_ms_p99']:.1f} / {f['health_ms_max']:.1f} |"
        )
        print(
            f"| new websocket, first live result, median / max s | {f['ws_first_live_s_median']:.2f} / {f['ws_first_live_s_max']:.2f} |"
        )
        print(
            f"| new SSE stream, first (journal) result, median / max s | {f['sse_first_s_median']:.3f} / {f['sse_first_s_max']:.3f} |"
        )
        print(
            f"| live results/s before / during | {f['live_results_per_s_before']:.2f} / {f['live_results_per_s_during']:.2f} |"
        )
        print(f"| server RSS with the upload pool, max MB | {f['server_rss_mb_max']:.0f} |")
    if "stalled" in report:
        print("\n## Stalled clients (a 24 MB backlog, never read; send timeout 5 s, close timeout 2 s)")
        print("| kind | clients | all dropped after s | connections closed |\n|---|---|---|---|")
        for kind, r in report["stalled"].items():
            after = "not within 60" if r["all_dropped_after_s"] is None else f"{r['all_dropped_after_s']:.1f}"
            print(f"| {kind} | {r['clients']} | {after} | {r['connections_closed']} |")
    if "soak" in report:
        s = report["soak"]
        print(f"\n## Soak: {s['seconds']:.0f} s, {s['readers']} websocket readers, an upload every 2 s")
        print(
            f"server RSS first / last / max: {s['rss_mb_first']:.0f} / {s['rss_mb_last']:.0f} / {s['rss_mb_max']:.0f} MB"
        )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the live service under hostile clients; websocket fan-out")
    parser.add_argument(
        "--protocol", choices=["fanout", "bombs", "flood", "stalled", "soak", "hardening"], default="fanout"
    )
    parser.add_argument("--clients", type=int, default=50)
    parser.add_argument("--stalled", type=int, default=5)
    parser.add_argument("--flooders", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=20.0)
    parser.add_argument("--out", type=Path, default=Path("bench-out/stream"))
    args = parser.parse_args(argv)
    if args.protocol == "fanout":
        return fanout(args)
    wanted = ["bombs", "flood", "stalled"] if args.protocol == "hardening" else [args.protocol]
    report: dict[str, Any] = {"machine": machine()}
    for name in wanted:
        with tempfile.TemporaryDirectory() as tmp:
            if name == "bombs":
                report["bombs"] = run_bombs(Path(tmp))
            elif name == "flood":
                report["flood"] = run_flood(Path(tmp), args.flooders, args.seconds)
            elif name == "stalled":
                report["stalled"] = run_stalled(Path(tmp))
            else:
                report["soak"] = run_soak(Path(tmp), args.seconds)
    print_hardening(report)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.protocol}.json"
    path.write_text(json.dumps(report, indent=1))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
