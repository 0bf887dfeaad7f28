"""Adversarial tests of the live service: each reproduces an attack (or a careless
integrator's mistake) against a real uvicorn on 127.0.0.1 and checks that it is repelled.

One section per surface: uploads, streams, auth/origin, config, health, restarts. Each test
is named after the attack it repels.
"""

from __future__ import annotations

import socket
import struct
import threading
import time
import zlib
from pathlib import Path

import httpx
import numpy as np
import pytest

from drivers.frame_files import write_frame
from drivers.recording import read_recording
from tests.service.conftest import PAYLOADS, health, live, settings_for, wait_for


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


@pytest.fixture()
def upload_server(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:
        yield server


# == uploads =================================================================================
def test_png_with_a_chunk_before_ihdr_declaring_60_megapixels_is_refused_unread(upload_server):
    # the old check read bytes 16-24 as IHDR's size; here they are a tEXt chunk's, and Pillow
    # accepts the file: 1 x 60 000 000 pixels, 3.65 GB when decoded
    body = SIG + png_chunk(b"tEXt", b"k\x00" + b"v" * 8) + ihdr(1, 60_000_000) + zero_rows_idat(1, 1000)
    body += png_chunk(b"IEND", b"")
    t0 = time.monotonic()
    r = post(upload_server, body)
    assert r.status_code == 400 and "IHDR" in r.json()["error"]
    assert time.monotonic() - t0 < 5


def test_png_with_a_second_ihdr_before_the_data_is_refused(upload_server):
    body = SIG + ihdr(64, 64) + ihdr(1, 60_000_000) + zero_rows_idat(1, 10) + png_chunk(b"IEND", b"")
    r = post(upload_server, body)
    assert r.status_code == 400 and "IHDR" in r.json()["error"]


def test_8192_square_png_of_zeros_is_refused_from_its_header(upload_server):
    body = SIG + ihdr(8192, 8192) + zero_rows_idat(8192, 8192) + png_chunk(b"IEND", b"")
    assert len(body) < 200_000
    t0 = time.monotonic()
    r = post(upload_server, body)
    assert r.status_code == 413 and "pixels" in r.json()["error"]
    assert time.monotonic() - t0 < 5
    assert (
        ctx_of(upload_server).uploads.stats()["in_flight"] == 0
        and ctx_of(upload_server).uploads._pool is None
    )


def test_tiff_declaring_20000_square_is_refused_from_its_tags(upload_server):
    r = post(upload_server, tiff([(20000, 20000)]), "image/tiff")
    assert r.status_code == 413 and "pixels" in r.json()["error"]
    assert ctx_of(upload_server).uploads._pool is None  # refused before any decoder ran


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


def test_flood_of_uploads_beyond_the_pool_gets_503_with_retry_after(recording, tmp_path, frame_png):
    s = settings_for(recording, tmp_path, replay_fps=0, upload_workers=1, upload_queue=0)
    with live(s) as server:
        first: list[httpx.Response] = []
        t = threading.Thread(target=lambda: first.append(post(server, frame_png, timeout=60)))
        t.start()
        wait_for(lambda: ctx_of(server).uploads.in_flight == 1, timeout=10, interval=0.005)
        second = post(server, frame_png)
        t.join(60)
    assert second.status_code == 503 and int(second.headers["retry-after"]) >= 1
    assert first[0].status_code == 200 and first[0].json()["codes"][0]["text"] == PAYLOADS[2]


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
