"""The live service against a real uvicorn on 127.0.0.1 with real websocket clients."""

from __future__ import annotations

import asyncio
import signal
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
import websockets

from fzascan.bench import harness
from fzascan.drivers.frame_files import write_frame
from fzascan.drivers.replay import ReplayDriver
from fzascan.service.settings import Settings
from tests.service.conftest import PAYLOADS, health, live, settings_for, wait_for

ROOT = Path(__file__).resolve().parents[2]


def collect(server, n: int, after: int = 0, query: str = "") -> list[dict]:
    """The first ``n`` results the websocket sends after ``after``."""
    got = harness.collect_results(
        server.port, lambda got: len(got) >= n, after=after, timeout_s=120.0, query=query
    )
    assert len(got) >= n, f"{len(got)} of {n} results within 120 s"
    return got[:n]


def test_every_frame_yields_a_result_with_the_right_payload(recording, tmp_path):
    started = time.time()
    with live(settings_for(recording, tmp_path, replay_fps=2.0, replay_lossless=True)) as server:
        results = collect(server, len(PAYLOADS))
        h = health(server)
    texts = [[c["text"] for c in r["codes"]] for r in results]
    assert texts == [[p] for p in PAYLOADS]
    assert [r["id"] for r in results] == list(range(1, len(PAYLOADS) + 1))
    assert all(r["codes"][0]["new"] for r in results)
    for r in results:
        assert abs(r["distance_mm"] - r["truth"]["distance_mm"]) / r["truth"]["distance_mm"] < 0.03
    # later frames' searches started near an earlier result's distance (its focus search, or
    # the shadow fit's refinement of it when that landed first); with two frames in flight,
    # a frame may be taken before the previous one's result is out
    hinted = [(i, r["live"]["focus_hint_mm"]) for i, r in enumerate(results) if r["live"]["focus_hint_mm"]]
    assert hinted and results[0]["live"]["focus_hint_mm"] is None
    for i, hint in hinted:
        assert any(abs(hint - r["distance_mm"]) / r["distance_mm"] < 0.03 for r in results[:i])
    assert h["worker"]["frames_scanned"] == len(PAYLOADS) and h["worker"]["frames_dropped"] == 0
    # every result says when its frame was captured and how long it took to be journaled
    # (in order of events: captured after the server started, journaled before received)
    received = time.time()
    for r in results:
        assert r["distance_source"] in ("focus", "refined", "tracked")
        assert started < r["frame"]["captured_s"] < received
        assert 0 < r["latency_ms"] and r["frame"]["captured_s"] + r["latency_ms"] / 1e3 < received
    captured = [r["frame"]["captured_s"] for r in results]
    assert captured == sorted(captured)


# The tests that expect a result for every frame replay losslessly: a scan takes 220-300 ms on
# these 2-core machines, and a live worker keeps only the newest frame, so at 2-4 fps a loaded
# machine would drop frames (measured: 2 fps failed with both cores busy).
def test_reconnect_with_after_gets_exactly_the_missed_results(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=4.0, replay_lossless=True)) as server:
        first = collect(server, 2)
        wait_for(lambda: health(server)["last_result_id"] >= len(PAYLOADS))
        rest = collect(server, len(PAYLOADS) - 2, after=first[-1]["id"])
    assert [r["id"] for r in first + rest] == list(range(1, len(PAYLOADS) + 1))


def test_sse_resumes_after_an_id(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=3.0, replay_lossless=True)) as server:
        wait_for(lambda: health(server)["last_result_id"] >= len(PAYLOADS))
        ids = []
        with httpx.stream("GET", server.url + "/events?after=3", timeout=10) as resp:
            assert resp.headers["content-type"].startswith("text/event-stream")
            for line in resp.iter_lines():
                if line.startswith("id: "):
                    ids.append(int(line[4:]))
                if len(ids) == len(PAYLOADS) - 3:
                    break
    assert ids == list(range(4, len(PAYLOADS) + 1))


def test_rest_results_and_preview(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=3.0, replay_lossless=True)) as server:
        wait_for(lambda: health(server)["last_result_id"] >= 3)
        page = httpx.get(server.url + "/results?after=1&limit=2").json()
        assert [r["id"] for r in page["results"]] == [2, 3] and page["last_id"] == 3
        assert httpx.get(server.url + "/results/2").json()["codes"][0]["text"] == PAYLOADS[1]
        assert httpx.get(server.url + "/results/999").status_code == 404
        assert httpx.get(server.url + "/results/latest").json()["id"] >= 3
        png = httpx.get(server.url + "/frames/latest.png?stage=bp")
        assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
        assert httpx.get(server.url + "/frames/latest.png?stage=x").status_code == 422
        metrics = httpx.get(server.url + "/metrics").text
        assert "fzascan_results_total" in metrics and "fzascan_scan_seconds_bucket" in metrics
        assert httpx.get(server.url + "/").text.startswith("<!doctype html>")


def test_config_is_validated_and_applied_live(recording, tmp_path):
    with live(settings_for(recording, tmp_path, replay_fps=0)) as server:
        assert httpx.get(server.url + "/config").json()["admm_iterations"] == 20
        ok = httpx.put(server.url + "/config", json={"admm_iterations": 10, "focus": "sweep"})
        assert ok.status_code == 200 and ok.json()["focus"] == "sweep"
        bad = httpx.put(server.url + "/config", json={"z_min_mm": 500})  # beyond z_max_mm: a conflict
        assert bad.status_code == 409 and "z_min_mm" in bad.json()["error"]
        fixed = httpx.put(server.url + "/config", json={"port": 1})
        assert fixed.status_code == 400 and "port" in fixed.json()["error"]
        still = httpx.put(server.url + "/config", json={"accumulate_frames": 2, "motion_threshold": 2.0})
        assert still.status_code == 200 and still.json()["accumulate_frames"] == 2
        accumulator = server.server.config.app.state.ctx.worker.accumulator
        assert (accumulator.max_frames, accumulator.threshold) == (2, 2.0)
        assert httpx.put(server.url + "/config", json={"motion_threshold": 0.5}).status_code == 400
        wait_for(lambda: httpx.get(server.url + "/results/latest").status_code == 200)
        wait_for(lambda: httpx.get(server.url + "/results/latest").json()["focus"]["strategy"] == "sweep")


def test_post_scan_good_and_bad_uploads(recording, tmp_path):
    frame = tmp_path / "f.png"
    from fzascan.drivers.recording import read_recording

    write_frame(frame, read_recording(recording).read(2))
    with live(settings_for(recording, tmp_path, replay_fps=0, max_upload_bytes=1_000_000)) as server:
        ok = httpx.post(
            server.url + "/scan",
            content=frame.read_bytes(),
            headers={"content-type": "image/png"},
            timeout=30,
        )
        assert ok.status_code == 200 and ok.json()["codes"][0]["text"] == PAYLOADS[2]
        cases = [
            (b"hello", "text/plain", 415),
            (b"hello", "application/octet-stream", 415),
            (frame.read_bytes(), "image/tiff", 415),
            (
                b"\x89PNG\r\n\x1a\n" + b"\x00" * 8 + b"\x00\x01\x00\x00\x00\x01\x00\x00" + b"\x00" * 40,
                "image/png",
                400,
            ),
            (b"\x89PNG\r\n\x1a\n" + b"\x00" * 100, "image/png", 400),
            (b"\x00" * 2_000_000, "image/png", 413),
        ]
        for body, ctype, status in cases:
            r = httpx.post(server.url + "/scan", content=body, headers={"content-type": ctype}, timeout=30)
            assert r.status_code == status, (ctype, r.text)
            assert "error" in r.json()
        npy = tmp_path / "nan.npy"
        np.save(npy, np.full((8, 8), np.nan))
        r = httpx.post(
            server.url + "/scan", content=npy.read_bytes(), headers={"content-type": "application/x-npy"}
        )
        assert r.status_code == 400 and "non-finite" in r.json()["error"]


def test_token_guards_everything_but_health(recording, tmp_path):
    token = "s3cret-token-0123456789"
    with pytest.raises(ValueError, match="FZASCAN_TOKEN"):
        Settings(driver="replay", source=recording, host="0.0.0.0")
    s = settings_for(recording, tmp_path, replay_fps=0, token=token)
    with live(s) as server:
        assert httpx.get(server.url + "/health").status_code == 200
        assert httpx.get(server.url + "/results").status_code == 401
        auth = {"Authorization": f"Bearer {token}"}
        assert httpx.get(server.url + "/results", headers=auth).status_code == 200

        async def ws_denied() -> int:
            try:
                async with websockets.connect(server.ws_url + "/ws/results") as ws:
                    await ws.recv()
            except websockets.InvalidStatus as exc:  # refused at the handshake
                return exc.response.status_code
            return 0

        assert asyncio.run(ws_denied()) == 403
        got = collect(server, 1, query=f"&token={token}")
        assert got[0]["id"] == 1


def test_faults_show_in_health_and_results_continue(recording, tmp_path):
    faults = [
        {"kind": "corrupt", "at": 1},
        {"kind": "stall", "at": 2, "duration_s": 2.5},
        {"kind": "disconnect", "at": 4, "duration_s": 0.5},
    ]
    driver = ReplayDriver(recording, fps=3.0, faults=faults)
    settings = settings_for(recording, tmp_path, read_timeout_s=0.5, replay_lossless=True)
    with live(settings, driver=driver) as server:
        seen = []
        wait_for(lambda: seen.append(health(server)) or seen[-1]["worker"]["state"] == "degraded", timeout=20)
        final = wait_for(
            lambda: (h := health(server))["worker"]["state"] == "ended" and h["last_result_id"] == 5 and h,
            timeout=40,
        )
        results = httpx.get(server.url + "/results?after=0").json()["results"]
    drv = final["driver"]
    assert (
        drv["incomplete"] == 1 and drv["timeouts"] >= 1 and drv["disconnects"] == 1 and drv["reconnects"] == 1
    )
    texts = [r["codes"][0]["text"] for r in results if r["codes"]]
    assert texts == [p for i, p in enumerate(PAYLOADS) if i != 1]  # all but the corrupt frame


def test_killed_server_loses_no_journaled_result(recording, tmp_path):
    env = harness.serve_env(tmp_path / "journal.sqlite3", FZASCAN_REPLAY_FPS="3")
    server = harness.start(recording, env, "--no-web", driver="replay")
    try:
        harness.wait_healthy(
            server.port, proc=server.proc, ready=lambda h: h["last_result_id"] >= 2, timeout_s=60
        )
        seen = httpx.get(server.url + "/results?after=0", timeout=5).json()["results"]
        server.proc.send_signal(signal.SIGKILL)  # no shutdown at all
        server.proc.wait(10)
        server = harness.start(recording, env, "--no-web", driver="replay")  # on a port of its own
        harness.wait_healthy(server.port, proc=server.proc, timeout_s=60)
        after = httpx.get(server.url + "/results?after=0&limit=1000", timeout=5).json()["results"]
    finally:
        server.proc.kill()
        server.proc.wait(10)
    ids = [r["id"] for r in after]
    assert ids == list(range(1, len(ids) + 1))  # monotonic, no gaps
    by_id = {r["id"]: r for r in after}
    for r in seen:
        assert by_id[r["id"]]["codes"] == r["codes"]
