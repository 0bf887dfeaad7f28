"""Adversarial tests of the live service: each reproduces an attack (or a careless
integrator's mistake) against a real uvicorn on 127.0.0.1 and checks that it is repelled.

One section per surface: uploads, streams, auth/origin, config, health, restarts. Each test
is named after the attack it repels.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import dataclasses
import hashlib
import hmac
import json
import logging
import os
import socket
import sqlite3
import struct
import subprocess
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets

from fzascan.bench import harness
from fzascan.drivers.frame_files import write_frame
from fzascan.drivers.recording import read_recording
from fzascan.drivers.replay import ReplayDriver
from fzascan.service.results import Journal, RepeatTracker, load_payload_key
from tests.service.conftest import PAYLOADS, health, live, live_server, settings_for, wait_for
from tests.service.test_kiosk import CHROMIUM, FLAGS, needs_chromium

KIOSK_FLAGS = [CHROMIUM, *FLAGS]


# -- helpers: hand-made files whose headers lie -----------------------------------------------
def png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def ihdr(width: int, height: int, bit_depth: int = 8) -> bytes:
    return png_chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, bit_depth, 0, 0, 0, 0))


def zero_rows_idat(width: int, rows: int) -> bytes:
    """IDAT of ``rows`` zero rows (filter byte + pixels), compressed: tiny on the wire."""
    comp = zlib.compressobj(9)
    row = b"\x00" * (width + 1)
    data = b"".join(comp.compress(row) for _ in range(rows)) + comp.flush()
    return png_chunk(b"IDAT", data)


SIG = b"\x89PNG\r\n\x1a\n"


def tiff(pages: list[tuple[int, int]], strip: bytes = b"\x00" * 64) -> bytes:
    """A little-endian classic TIFF whose pages declare the given (rows, columns), uncompressed
    8-bit, each pointing at the same small strip (so the file stays small whatever it declares)."""
    out = bytearray(b"II*\x00" + struct.pack("<I", 8))
    strip_at = 0
    entries_per_page = 9
    ifd_size = 2 + entries_per_page * 12 + 4
    first = 8
    strip_at = first + ifd_size * len(pages)
    for i, (rows, cols) in enumerate(pages):
        nxt = first + ifd_size * (i + 1) if i + 1 < len(pages) else 0
        entries = [
            (256, 4, 1, cols),
            (257, 4, 1, rows),
            (258, 3, 1, 8),
            (259, 3, 1, 1),
            (262, 3, 1, 1),
            (273, 4, 1, strip_at),
            (277, 3, 1, 1),
            (278, 4, 1, rows),
            (279, 4, 1, rows * cols),
        ]
        out += struct.pack("<H", len(entries))
        for tag, kind, count, value in entries:
            packed = struct.pack("<H", value) + b"\x00\x00" if kind == 3 else struct.pack("<I", value)
            out += struct.pack("<HHI", tag, kind, count) + packed
        out += struct.pack("<I", nxt)
    return bytes(out) + strip


def post(server, body: bytes, ctype: str = "image/png", timeout: float = 20.0) -> httpx.Response:
    return httpx.post(server.url + "/scan", content=body, headers={"content-type": ctype}, timeout=timeout)


def ctx_of(server):
    return server.server.config.app.state.ctx


@pytest.fixture()
def frame_png(recording: Path, tmp_path: Path) -> bytes:
    path = tmp_path / "f.png"
    write_frame(path, read_recording(recording).read(2))
    return path.read_bytes()


@pytest.fixture(scope="module")
def upload_server(recording, tmp_path_factory):
    """One server for the attacks that change nothing (refused bodies, reads)."""
    with live(settings_for(recording, tmp_path_factory.mktemp("upload"), replay_fps=0)) as server:
        yield server


# == uploads =================================================================================
def test_png_with_a_chunk_before_ihdr_declaring_60_megapixels_is_refused_unread(upload_server):
    # the old check read bytes 16-24 as IHDR's size; here they are a tEXt chunk's, and Pillow
    # accepts the file: 1 x 60 000 000 pixels, 3.65 GB when decoded
    body = SIG + png_chunk(b"tEXt", b"k\x00" + b"v" * 8) + ihdr(1, 60_000_000) + zero_rows_idat(1, 1000)
    body += png_chunk(b"IEND", b"")
    scheduled = ctx_of(upload_server).uploads.scheduled
    r = post(upload_server, body)
    assert r.status_code == 400 and "IHDR" in r.json()["error"]
    assert ctx_of(upload_server).uploads.scheduled == scheduled  # no decoder ever saw it


def test_png_with_a_second_ihdr_before_the_data_is_refused(upload_server):
    body = SIG + ihdr(64, 64) + ihdr(1, 60_000_000) + zero_rows_idat(1, 10) + png_chunk(b"IEND", b"")
    r = post(upload_server, body)
    assert r.status_code == 400 and "IHDR" in r.json()["error"]


def test_8192_square_png_of_zeros_is_refused_from_its_header(upload_server):
    body = SIG + ihdr(8192, 8192) + zero_rows_idat(8192, 8192) + png_chunk(b"IEND", b"")
    assert len(body) < 200_000
    scheduled = ctx_of(upload_server).uploads.scheduled
    r = post(upload_server, body)
    assert r.status_code == 413 and "pixels" in r.json()["error"]
    assert ctx_of(upload_server).uploads.scheduled == scheduled  # no decoder ever saw it


def test_tiff_declaring_20000_square_is_refused_from_its_tags(upload_server):
    scheduled = ctx_of(upload_server).uploads.scheduled
    r = post(upload_server, tiff([(20000, 20000)]), "image/tiff")
    assert r.status_code == 413 and "pixels" in r.json()["error"]
    assert ctx_of(upload_server).uploads.scheduled == scheduled  # refused before any decoder ran


def test_tiff_hiding_a_huge_second_page_is_refused(upload_server):
    r = post(upload_server, tiff([(64, 64), (20000, 20000)]), "image/tiff")
    assert r.status_code == 400 and "page" in r.json()["error"]


def test_tiff_with_a_looping_page_chain_is_refused(upload_server):
    body = bytearray(tiff([(64, 64)]))
    body[8 + 2 + 9 * 12 : 8 + 2 + 9 * 12 + 4] = struct.pack("<I", 8)  # next IFD: itself
    r = post(upload_server, bytes(body), "image/tiff")
    assert r.status_code == 400


def test_upload_larger_than_the_camera_frame_is_refused_by_the_pixel_cap(recording, tmp_path):
    big = tmp_path / "big.npy"
    np.save(big, np.zeros((600, 600), np.uint16))  # the replay's camera is 512 x 512
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:
        r = post(server, big.read_bytes(), "application/x-npy")
        assert r.status_code == 413 and "262144 pixels" in r.json()["error"]
    with live(settings_for(recording, tmp_path, replay_fps=0, max_upload_pixels=600 * 600)) as server:
        assert post(server, big.read_bytes(), "application/x-npy").status_code != 413


def test_npy_declaring_a_huge_string_dtype_is_refused(upload_server):
    header = "{'descr': '<U100000000', 'fortran_order': False, 'shape': (4, 4), }"
    header += " " * (-(len(header) + 11) % 64) + "\n"
    body = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(header)) + header.encode()
    r = post(upload_server, body, "application/x-npy")
    assert r.status_code == 400 and "integers or floats" in r.json()["error"]


def test_flood_of_uploads_beyond_the_pool_gets_503_and_cannot_outrank_the_live_stream(
    recording, tmp_path, frame_png
):
    # the recording looped: the camera shows codes throughout, so the uploads yield to it
    s = settings_for(recording, tmp_path, replay_fps=0, replay_loop=True, upload_workers=1, upload_queue=0)
    with live(s) as server:
        first: list[httpx.Response] = []
        t = threading.Thread(target=lambda: first.append(post(server, frame_png, timeout=60)))
        t.start()
        wait_for(lambda: ctx_of(server).uploads.in_flight == 1, timeout=10, interval=0.005)
        second = post(server, frame_png)
        t.join(60)
        # the pool's processes yield the cores to the live stream's scans
        niceness = {os.getpriority(os.PRIO_PROCESS, pid) for pid in child_pids()}
        metrics = httpx.get(server.url + "/metrics", timeout=10).text
    assert 'fzascan_uploads_total{outcome="refused_busy"} 1.0' in metrics
    assert 'fzascan_uploads_total{outcome="scheduled"} 1.0' in metrics
    assert second.status_code == 503 and int(second.headers["retry-after"]) >= 1
    assert first[0].status_code == 200 and first[0].json()["codes"][0]["text"] == PAYLOADS[2]
    assert niceness == {os.getpriority(os.PRIO_PROCESS, 0) + 10}


def child_pids() -> list[int]:
    """This process's spawned multiprocessing children (the upload pool's workers)."""
    pids = []
    for task in Path("/proc/self/task").iterdir():
        try:
            children = (task / "children").read_text().split()
        except OSError:  # the thread ended between the listing and the read
            continue
        for pid in children:
            with contextlib.suppress(OSError):
                if "spawn_main" in Path(f"/proc/{pid}/cmdline").read_text():
                    pids.append(int(pid))
    return pids


def test_upload_scan_over_its_time_budget_is_stopped(recording, tmp_path, frame_png):
    with live(settings_for(recording, tmp_path, replay_fps=0, upload_timeout_s=0.05)) as server:
        r = post(server, frame_png, timeout=60)
        stats = health(server)["uploads"]
    assert r.status_code == 503 and "time budget" in r.json()["error"] and "retry-after" in r.headers
    assert stats["timed_out"] == 1 and stats["in_flight"] == 0


def test_upload_whose_client_hung_up_is_stopped(recording, tmp_path, frame_png):
    with live(settings_for(recording, tmp_path, replay_fps=0, upload_timeout_s=600)) as server:
        uploads = ctx_of(server).uploads
        sock = socket.create_connection(("127.0.0.1", server.port))
        head = (
            f"POST /scan HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\nContent-Type: image/png\r\n"
            f"Content-Length: {len(frame_png)}\r\n\r\n"
        )
        sock.sendall(head.encode() + frame_png)
        wait_for(lambda: uploads.in_flight == 1, timeout=10, interval=0.005)
        sock.close()
        wait_for(lambda: uploads.abandoned == 1 and uploads.in_flight == 0, timeout=5)
        # the pool still serves the next client
        with httpx.Client() as client:
            r = client.post(
                server.url + "/scan", content=frame_png, headers={"content-type": "image/png"}, timeout=60
            )
    assert r.status_code == 200


def test_multipart_form_upload_is_scanned_like_a_raw_body(upload_server, frame_png):
    r = httpx.post(
        upload_server.url + "/scan", files={"frame": ("f.png", frame_png, "image/png")}, timeout=60
    )
    assert r.status_code == 200, r.text
    assert r.json()["codes"][0]["text"] == PAYLOADS[2]
    lie = httpx.post(upload_server.url + "/scan", files={"frame": ("f.png", b"GIF89a....", "image/png")})
    assert lie.status_code == 415


@pytest.mark.parametrize(
    ("body", "ctype"),
    [
        (SIG + ihdr(64, 64) + png_chunk(b"IDAT", b"not zlib at all") + png_chunk(b"IEND", b""), "image/png"),
        (SIG + ihdr(64, 64)[:-4] + b"\x00\x00\x00\x00" + zero_rows_idat(64, 64), "image/png"),  # bad CRC
        (tiff([(64, 64)], strip=b""), "image/tiff"),
    ],
    ids=["png-data", "png-crc", "tiff"],
)
def test_corrupt_upload_errors_show_no_server_path(upload_server, body, ctype):
    r = post(upload_server, body, ctype, timeout=60)
    assert r.status_code == 400
    error = r.json()["error"]
    assert "tmp" not in error and "upload." not in error and "/" not in error.replace("8- or 16-bit", "")


# == streams =================================================================================
def fill_journal(path: Path, n: int, pad: int = 4000, **extra) -> None:
    """A journal that already holds ``n`` results of about ``pad`` bytes each (a backlog a
    client catches up on: enough to fill any socket buffer at once)."""
    from tests.service.test_schema import minimal_record

    journal = Journal(path)
    for i in range(n):
        # a declared record (REST answers only those), padded in its free-form truth
        record = {**minimal_record(), "distance_mm": 200.0 + i, "truth": {"pad": "x" * pad}, **extra}
        journal.append(record)
    journal.close()


def strict_loads(text: str):
    def refuse(name):
        raise ValueError(f"not JSON: {name}")

    return json.loads(text, parse_constant=refuse)


def stalled_socket(server, request: bytes) -> socket.socket:
    """A client that sends ``request`` and then never reads (a tiny receive buffer)."""
    return harness.stalled_client(server.port, request, rcvbuf=4096)


def ws_handshake(server, path: str, extra: str = "") -> bytes:
    return harness.websocket_request(server.port, path, extra)


def open_connections(server) -> int:
    return len(server.server.server_state.connections)


def stream_settings(recording, tmp_path, **kw):
    return settings_for(
        recording, tmp_path, replay_fps=0, stream_send_timeout_s=0.5, stream_close_timeout_s=0.5, **kw
    )


def test_stalled_websocket_client_is_unsubscribed_and_aborted(recording, tmp_path):
    fill_journal(tmp_path / "journal.sqlite3", 400, pad=60_000)
    with live(stream_settings(recording, tmp_path)) as server:
        c = ctx_of(server)
        sock = stalled_socket(server, ws_handshake(server, "/ws/results?after=0"))
        try:
            wait_for(lambda: c.broadcaster.overflows >= 1, timeout=10)
            # close frame stuck behind the unread backlog: aborted after the close timeout (the
            # client never reads, so nothing but the server's own timers can end it)
            wait_for(lambda: not c.broadcaster.subscribers and open_connections(server) == 0, timeout=30)
        finally:
            sock.close()


def test_stalled_sse_client_is_dropped_within_its_send_timeout(recording, tmp_path):
    fill_journal(tmp_path / "journal.sqlite3", 400, pad=60_000)
    with live(stream_settings(recording, tmp_path)) as server:
        c = ctx_of(server)
        request = f"GET /events?after=0 HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode()
        sock = stalled_socket(server, request)
        try:
            wait_for(lambda: c.broadcaster.subscribers, timeout=5)
            wait_for(lambda: not c.broadcaster.subscribers and open_connections(server) == 0, timeout=5)
            assert c.broadcaster.overflows >= 1
        finally:
            sock.close()


def test_idle_sse_stream_gets_heartbeats(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, sse_heartbeat_s=0.2)) as server:
        wait_for(lambda: health(server)["worker"]["state"] == "ended", timeout=60)
        last = health(server)["last_result_id"]
        beats = 0
        with httpx.stream("GET", server.url + f"/events?after={last}", timeout=5) as resp:
            for line in resp.iter_lines():
                beats += line.startswith(":")
                if beats == 3:
                    break
    assert beats == 3


def test_non_finite_numbers_reach_websocket_and_sse_as_strict_json(recording, tmp_path):
    # a declared record (REST answers only those) whose solver figures are not finite
    from tests.service.test_schema import minimal_record

    record = minimal_record()
    record["quality"].update(objective=float("nan"), primal_residual=float("inf"))
    journal = Journal(tmp_path / "journal.sqlite3")
    journal.append(record)
    journal.close()
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:

        async def first_ws() -> str:
            async with websockets.connect(server.ws_url + "/ws/results?after=0") as ws:
                return await asyncio.wait_for(ws.recv(), 10)

        ws_row = strict_loads(asyncio.run(first_ws()))
        with httpx.stream("GET", server.url + "/events?after=0", timeout=10) as resp:
            data = next(line[6:] for line in resp.iter_lines() if line.startswith("data: "))
        rest = strict_loads(httpx.get(server.url + "/results/1").text)
    for row in (ws_row, strict_loads(data), rest):
        assert row["quality"]["objective"] is None and row["quality"]["primal_residual"] is None


@pytest.mark.parametrize(
    "path", ["/results?after=100000000000000000000", "/results/100000000000000000000", "/events?after=10**20"]
)
def test_huge_result_ids_get_4xx_not_500(upload_server, path):
    r = httpx.get(upload_server.url + path.replace("10**20", str(10**20)), timeout=10)
    assert 400 <= r.status_code < 500, r.text


def test_huge_last_event_id_gets_422(upload_server):
    r = httpx.get(upload_server.url + "/events", headers={"last-event-id": str(10**20)}, timeout=10)
    assert r.status_code == 422 and "last-event-id" in r.json()["error"], r.text


def test_websocket_with_a_huge_after_is_refused_at_the_handshake(upload_server):
    async def status() -> int:
        try:
            async with websockets.connect(upload_server.ws_url + f"/ws/results?after={10**20}") as ws:
                await asyncio.wait_for(ws.recv(), 3)
        except websockets.InvalidStatus as exc:
            return exc.response.status_code
        return 0

    assert asyncio.run(status()) == 403


def test_subscriber_flood_beyond_the_cap_is_refused(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, max_stream_clients=2)) as server:

        async def flood() -> tuple[int, int]:
            kept = [await websockets.connect(server.ws_url + "/ws/results?after=0") for _ in range(2)]
            try:
                try:
                    async with websockets.connect(server.ws_url + "/ws/results?after=0") as ws:
                        await asyncio.wait_for(ws.recv(), 3)
                    ws_status = 0
                except websockets.InvalidStatus as exc:
                    ws_status = exc.response.status_code
                async with httpx.AsyncClient() as client:
                    sse = await client.get(server.url + "/events?after=0", timeout=5)
                return ws_status, sse.status_code
            finally:
                for ws in kept:
                    await ws.close()

        ws_status, sse_status = asyncio.run(flood())
    assert ws_status == 403 and sse_status == 503


def test_saturated_default_thread_pool_does_not_starve_new_streams(recording, tmp_path):
    fill_journal(tmp_path / "journal.sqlite3", 3, pad=10)
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:
        loop = ctx_of(server).broadcaster.loop
        release = threading.Event()
        # whatever else fills asyncio's default executor (here: 32 blocked jobs)
        for _ in range(32):
            loop.call_soon_threadsafe(loop.run_in_executor, None, release.wait, 30)
        try:
            # the first result while the 32 jobs still hold the pool (they end at the release,
            # or after 30 s: past this read's 10 s timeout, so a starved stream fails here)
            with httpx.stream("GET", server.url + "/events?after=0", timeout=10) as resp:
                first = next(line for line in resp.iter_lines() if line.startswith("data: "))
            r = httpx.get(server.url + "/results?after=0", timeout=10)
        finally:
            release.set()
    assert json.loads(first.removeprefix("data: "))["id"] == 1 and r.status_code == 200


def test_more_connections_than_the_limit_get_503(recording, tmp_path):
    with live_server(settings_for(recording, tmp_path, replay_fps=0, max_connections=4)) as server:
        held = [stalled_socket(server, ws_handshake(server, "/ws/results?after=0")) for _ in range(4)]
        try:
            wait_for(lambda: open_connections(server) >= 4, timeout=5)
            r = httpx.get(server.url + "/results", timeout=5)
        finally:
            for sock in held:
                sock.close()
    assert r.status_code == 503


# == authentication and origin ===============================================================
TOKEN = "s3cret-token-0123456789"


class LogCapture(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.DEBUG)
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(record.getMessage())


@contextlib.contextmanager
def uvicorn_logs():
    """Every line uvicorn and the service log while inside (access logs included)."""
    capture = LogCapture()
    names = ("uvicorn.access", "uvicorn.error", "fzascan", "")
    loggers = [logging.getLogger(n) for n in names]
    levels = [lg.level for lg in loggers]
    for lg in loggers[:3]:
        lg.setLevel(logging.INFO)
        lg.addHandler(capture)
    try:
        yield capture
    finally:
        for lg, level in zip(loggers, levels, strict=True):
            lg.setLevel(level)
            lg.removeHandler(capture)


def bearer_subprotocols(token: str) -> list[str]:
    encoded = base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")
    return ["fzascan", f"fzascan.bearer.{encoded}"]


async def ws_status(url: str, **kw) -> int:
    """101 when the websocket opened (and gave a first message), else the refusal's status."""
    try:
        async with websockets.connect(url, **kw) as ws:
            await asyncio.wait_for(ws.recv(), 20)
            return 101
    except websockets.InvalidStatus as exc:
        return exc.response.status_code


def test_query_string_token_never_reaches_the_logs(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, token=TOKEN)) as server, uvicorn_logs() as logs:
        httpx.get(server.url + f"/results?token={TOKEN}", timeout=5)
        assert asyncio.run(ws_status(server.ws_url + f"/ws/results?after=0&token={TOKEN}")) == 101
        time.sleep(0.2)
    assert any("/ws/results" in line for line in logs.lines)  # the lines were logged ...
    assert not any(TOKEN in line for line in logs.lines)  # ... without the token


def test_browser_token_as_websocket_subprotocol_opens_the_stream(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, token=TOKEN)) as server:
        url = server.ws_url + "/ws/results?after=0"
        ok = asyncio.run(ws_status(url, subprotocols=bearer_subprotocols(TOKEN)))
        wrong = asyncio.run(ws_status(url, subprotocols=bearer_subprotocols(TOKEN + "x")))
    assert (ok, wrong) == (101, 403)


@needs_chromium
def test_kiosk_page_with_a_token_keeps_it_out_of_the_logs(recording, tmp_path):
    with (
        live(settings_for(recording, tmp_path, replay_fps=3.0, token=TOKEN)) as server,
        uvicorn_logs() as logs,
    ):
        auth = {"Authorization": f"Bearer {TOKEN}"}
        wait_for(
            lambda: httpx.get(server.url + "/results/latest", headers=auth).status_code == 200, timeout=60
        )
        # headless Chromium's virtual time budget runs out before the websocket's first
        # message on a loaded machine now and then: a second page load, not a weaker check
        for attempt in range(2):
            dom = subprocess.run(
                [
                    *KIOSK_FLAGS,
                    f"--user-data-dir={tmp_path / f'profile{attempt}'}",
                    "--dump-dom",
                    server.url + f"/#token={TOKEN}",
                ],
                capture_output=True,
                text=True,
                timeout=90,
            ).stdout
            if 'class="conn conn-open"' in dom:
                break
    assert 'class="conn conn-open"' in dom and 'id="payload" class="payload">PAY-' in dom
    assert any("/ws/results" in line for line in logs.lines)
    assert not any(TOKEN in line for line in logs.lines)


def test_non_ascii_token_gets_401_not_500(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, token=TOKEN)) as server:
        r = httpx.get(
            server.url + "/results", headers={"authorization": "Bearer s3cr\xe9t".encode("latin-1")}
        )
        url = server.ws_url + "/ws/results?after=0"
        query = asyncio.run(ws_status(url + "&token=%C3%A9t%C3%A9"))
        header = asyncio.run(ws_status(url, additional_headers={"authorization": "Bearer \xe9t\xe9"}))
    assert r.status_code == 401 and query == 403 and header == 403


@pytest.mark.parametrize("method", ["GET /results", "POST /scan", "GET /health"])
def test_dns_rebinding_host_is_refused_without_a_token(upload_server, frame_png, method):
    verb, path = method.split()
    r = httpx.request(
        verb,
        upload_server.url + path,
        headers={"host": f"evil.example:{upload_server.port}"},
        content=frame_png,
    )
    assert r.status_code == 400 and r.json()["error"] == "host not allowed"


def test_cross_site_page_cannot_read_the_stream_or_start_scans(upload_server, frame_png):
    evil = {"origin": "http://evil.example"}
    own = {"origin": f"http://127.0.0.1:{upload_server.port}"}
    # a cross-site fetch without a content type is a "simple request": no preflight
    scan = httpx.post(
        upload_server.url + "/scan", content=frame_png, headers={**evil, "content-type": "text/plain"}
    )
    read = httpx.get(upload_server.url + "/results", headers=evil)
    url = upload_server.ws_url + "/ws/results?after=0"
    ws_evil = asyncio.run(ws_status(url, origin="http://evil.example"))
    ws_own = asyncio.run(ws_status(url, origin=own["origin"]))
    assert scan.status_code == 403 and read.status_code == 403 and ws_evil == 403
    assert httpx.get(upload_server.url + "/results", headers=own).status_code == 200 and ws_own == 101


# == live configuration ======================================================================
@pytest.fixture(scope="module")
def config_server(recording, tmp_path_factory):
    """One server for the refused changes (each checks that nothing changed)."""
    with live(settings_for(recording, tmp_path_factory.mktemp("config"), replay_fps=0)) as server:
        yield server


BAD_CONFIG_BODIES = {
    "a sweep of 20000 planes": b'{"z_max_mm": 1e5}',
    "a distance of 1e-300 mm": b'{"z_min_mm": 1e-300}',
    "tau of 1e300": b'{"admm_tau": 1e300}',
    "tau of Infinity": b'{"admm_tau": Infinity}',
    "tau of NaN": b'{"admm_tau": NaN}',
    "5000 iterations": b'{"admm_iterations": 5000}',
    "binning 10000": b'{"binning": 10000}',
    "binning 16 on a 512 x 512 camera": b'{"binning": 16}',
    "an unknown key": b'{"z_min_mm": 120, "turbo": true}',
    "a non-UTF-8 body": b'{"focus": "\xff\xfe"}',
    "100000-deep JSON": b"[" * 100_000 + b"]" * 100_000,
    "5000-deep JSON within the size bound": b'{"focus": ' + b"[" * 5000 + b"]" * 5000 + b"}",
    "a JSON list": b"[1, 2]",
}


@pytest.mark.parametrize("attack", list(BAD_CONFIG_BODIES))
def test_out_of_range_or_malformed_config_is_refused_and_the_old_one_kept(config_server, attack):
    c = ctx_of(config_server)
    before = httpx.get(config_server.url + "/config").json()
    options = c.worker.options
    r = httpx.put(
        config_server.url + "/config",
        content=BAD_CONFIG_BODIES[attack],
        headers={"content-type": "application/json"},
        timeout=10,
    )
    assert r.status_code in (400, 409, 413), r.text  # 409: each key valid, the whole not
    assert httpx.get(config_server.url + "/config").json() == before
    assert c.worker.options is options


def test_live_config_model_covers_exactly_the_live_settings():
    from fzascan.service.live_config import LiveConfig
    from fzascan.service.settings import LIVE_SETTINGS

    assert set(LiveConfig.model_fields) == set(LIVE_SETTINGS)


def test_a_valid_change_still_applies_after_refused_ones(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:
        assert httpx.put(server.url + "/config", json={"z_max_mm": 1e5}).status_code == 400
        ok = httpx.put(
            server.url + "/config", json={"z_min_mm": 150, "z_max_mm": 350, "admm_tau": 0.2, "binning": 8}
        )
        assert ok.status_code == 200 and ok.json()["z_max_mm"] == 350
        assert ctx_of(server).worker.options.z_range_mm == (150, 350)


# == health ==================================================================================
class NaNReplay(ReplayDriver):
    """A camera whose frames are all NaN: every scan fails, no result ever comes."""

    def read(self, timeout_s: float):
        frame = super().read(timeout_s)
        return dataclasses.replace(frame, pixels=np.full(frame.pixels.shape, np.nan))


class DyingReplay(ReplayDriver):
    """A driver whose read ends its calling thread after two frames (a BaseException that no
    ``except Exception`` catches, as a C extension's fatal error or a stray SystemExit would)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.reads = 0

    def read(self, timeout_s: float):
        self.reads += 1
        if self.reads > 2:
            raise SystemExit("driver thread ends")
        return super().read(timeout_s)


class HangingReplay(ReplayDriver):
    """A driver whose read hangs far past its timeout after the first frame (a wedged USB read)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.reads = 0
        self.release = threading.Event()

    def read(self, timeout_s: float):
        self.reads += 1
        if self.reads > 1:
            self.release.wait(60)
        return super().read(timeout_s)


def test_frames_that_never_give_a_result_make_health_degraded(recording, tmp_path):
    s = settings_for(recording, tmp_path, replay_loop=True, health_stale_s=1.0, health_error_burst=3)
    with live(s, driver=NaNReplay(recording, fps=10.0, loop=True)) as server:
        h = wait_for(
            lambda: (h := health(server))["status"] == "degraded" and len(h["problems"]) >= 2 and h, 60
        )
    assert h["worker"]["scan_errors"] >= 3 and h["last_result_id"] == 0
    assert any("no result" in p for p in h["problems"]) and any("scan errors" in p for p in h["problems"])


@pytest.mark.filterwarnings(
    "ignore::pytest.PytestUnhandledThreadExceptionWarning"
)  # the thread dies on purpose
def test_a_dead_worker_thread_makes_health_degraded(recording, tmp_path):
    driver = DyingReplay(recording, fps=5.0, loop=True)
    with live(settings_for(recording, tmp_path, replay_loop=True), driver=driver) as server:
        h = wait_for(lambda: (h := health(server))["status"] == "degraded" and h, timeout=60)
    assert any("fzascan-capture" in p for p in h["problems"])


def test_healthy_service_reports_ok_without_problems(recording, tmp_path):
    s = settings_for(recording, tmp_path, replay_fps=2.0, replay_loop=True, replay_lossless=True)
    with live(s) as server:
        wait_for(lambda: health(server)["last_result_id"] >= 2, timeout=60)
        h = health(server)
    assert h["status"] == "ok" and h["problems"] == []


def test_a_hung_driver_read_does_not_hold_shutdown(recording, tmp_path):
    driver = HangingReplay(recording, fps=5.0, loop=True)
    s = settings_for(recording, tmp_path, replay_loop=True, shutdown_timeout_s=1.0)
    server = live(s, driver=driver)
    running = server.__enter__()
    try:
        wait_for(lambda: driver.reads > 1, timeout=60)
    finally:
        server.__exit__(None, None, None)
        stopped_while_hung = not running.thread.is_alive()  # the read is released only below
        driver.release.set()
    assert stopped_while_hung


# == restarts and payloads at rest ===========================================================
def lossless(recording, tmp_path, **kw):
    return settings_for(recording, tmp_path, replay_fps=4.0, replay_lossless=True, **kw)


def journaled_codes(server) -> list[dict]:
    rows = httpx.get(server.url + "/results?after=0&limit=1000", timeout=10).json()["results"]
    return [{"id": r["id"], **code} for r in rows for code in r["codes"]]


def test_restart_does_not_mark_a_payload_seen_within_the_window_new(recording, tmp_path):
    n = len(PAYLOADS)
    with live(lossless(recording, tmp_path, repeat_window_s=600)) as server:
        wait_for(lambda: health(server)["last_result_id"] >= n, timeout=90)
    # a restart as after kill -9: nothing but the journal survives
    with live(lossless(recording, tmp_path, repeat_window_s=600)) as server:
        wait_for(lambda: health(server)["last_result_id"] >= 2 * n, timeout=90)
        codes = journaled_codes(server)
    first, second = [c for c in codes if c["id"] <= n], [c for c in codes if c["id"] > n]
    assert [c["text"] for c in first] == PAYLOADS and all(c["new"] for c in first)
    assert [c["text"] for c in second] == PAYLOADS and not any(c["new"] for c in second)


def test_log_payload_hashes_cannot_be_reversed_by_guessing(recording, tmp_path):
    with live(lossless(recording, tmp_path)) as server, uvicorn_logs() as logs:
        wait_for(lambda: health(server)["last_result_id"] >= len(PAYLOADS), timeout=90)
    key_file = tmp_path / "journal.sqlite3.key"
    assert key_file.stat().st_mode & 0o777 == 0o600
    key = bytes.fromhex(key_file.read_text().strip())
    text = "\n".join(logs.lines)
    for payload in PAYLOADS:
        assert payload not in text
        assert hashlib.sha256(payload.encode()).hexdigest()[:12] not in text  # the old, guessable name
        assert hmac.new(key, payload.encode(), hashlib.sha256).hexdigest()[:16] in text
    assert load_payload_key(tmp_path / "journal.sqlite3") == key  # the same names after a restart


def fill_aged_journal(path: Path, old: int, new: int, age_s: float, pad: int) -> None:
    from tests.service.test_schema import minimal_record

    record = json.dumps({**minimal_record(), "truth": {"pad": "x" * pad}})  # declared: REST reads it
    Journal(path).close()
    db = sqlite3.connect(path)
    now = time.time()
    with db:
        db.executemany(
            "INSERT INTO results (created_s, record) VALUES (?, ?)",
            [(now - age_s if i < old else now, record) for i in range(old + new)],
        )
    db.close()


def test_journal_grows_no_further_than_its_age_and_size_limits(recording, tmp_path):
    fill_aged_journal(tmp_path / "journal.sqlite3", old=300, new=300, age_s=40 * 86_400, pad=20_000)
    s = lossless(recording, tmp_path, retention_days=30, retention_max_mb=2, retention_interval_s=0.2)
    with live(s) as server:
        wait_for(lambda: health(server)["last_result_id"] >= 600 + len(PAYLOADS), timeout=90)
        wait_for(lambda: health(server)["retention"]["passes"] >= 2, timeout=10)
        kept = httpx.get(server.url + "/results?after=0&limit=1000", timeout=10).json()["results"]
        retention = health(server)["retention"]
    assert retention["deleted_by_age"] == 300 and retention["deleted_by_size"] > 0
    assert retention["data_mb"] <= 2.0 and retention["oldest_age_s"] < 86_400
    ids = [r["id"] for r in kept]
    assert ids == sorted(ids) and ids[-1] == 600 + len(PAYLOADS)  # the newest are kept, in order
    assert [c["text"] for r in kept[-len(PAYLOADS) :] for c in r["codes"]] == PAYLOADS


def test_sse_clients_that_hang_up_at_once_do_not_use_up_the_subscriber_slots(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0, max_stream_clients=2)) as server:
        for _ in range(10):  # the request, then gone before reading a byte of the response
            sock = socket.create_connection(("127.0.0.1", server.port))
            sock.sendall(f"GET /events?after=0 HTTP/1.1\r\nHost: 127.0.0.1:{server.port}\r\n\r\n".encode())
            sock.close()
        # The server may take up a hung-up request only after this loop ends, so an empty
        # subscriber set proves nothing at once: the slots must come free within seconds.
        deadline = time.monotonic() + 15
        while True:
            with httpx.stream("GET", server.url + "/events?after=0", timeout=20) as resp:
                if resp.status_code == 200:
                    assert next(line for line in resp.iter_lines() if line.startswith("data: "))
                    break
                assert resp.status_code == 503 and resp.headers["retry-after"]
            assert time.monotonic() < deadline, "hung-up SSE clients still hold the subscriber slots"
            time.sleep(0.2)
        wait_for(lambda: not ctx_of(server).broadcaster.subscribers, timeout=10)  # the last one too


def test_repeat_state_restored_from_the_journal_forgets_what_is_outside_the_window(tmp_path):
    journal = Journal(tmp_path / "j.sqlite3")
    journal.append({"codes": [{"text": "OLD"}, {"text": "RECENT"}]})
    with journal._lock:  # OLD was journaled 100 s ago
        journal._db.execute("UPDATE results SET created_s = created_s - 100")
    journal.append({"codes": [{"text": "RECENT"}]})
    journal.append({"codes": [{"text": "NAN"}], "sharpness": float("nan")})  # not JSON to SQLite
    tracker = RepeatTracker.from_journal(journal, window_s=30)
    journal.close()
    now = time.monotonic()
    assert tracker.check("OLD", now) is True and tracker.check("RECENT", now) is False
    assert tracker.check("NAN", now) is False
