"""The upload pool started with the service: warm before ``/health`` says ok, and each scan's
process yielding the cores to the live stream only while the camera shows something."""

from __future__ import annotations

import asyncio
import io
import multiprocessing
import os
import threading

import httpx
import numpy as np

from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions
from fzascan.service.uploads import UPLOAD_NICENESS, LiveActivity, UploadPool
from fzascan.service.worker.state import WorkerState
from tests.conftest import qr_frame
from tests.service.conftest import PAYLOADS, live, settings_for, wait_for

CAM = PRESETS["paper-sim"]


def npy(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, frame)
    return buf.getvalue()


def pool_pids() -> list[int]:
    return [p.pid for p in multiprocessing.active_children() if p.pid is not None]


def can_lower_niceness() -> bool:
    """Whether a thread of this process may lower a niceness it raised, as the pool's
    processes (its children, with its limits and capabilities) may: tried on a thread of its
    own (niceness is per thread), so nothing else here changes."""
    result: list[bool] = []

    def probe() -> None:
        tid = threading.get_native_id()
        base = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, base + 1)
        try:
            os.setpriority(os.PRIO_PROCESS, tid, base)
            result.append(True)
        except PermissionError:
            result.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return result == [True]


def uploads_of(server) -> UploadPool:
    return server.server.config.app.state.ctx.uploads


def test_health_says_ok_only_once_every_upload_process_has_warmed_up(recording, tmp_path):
    s = settings_for(recording, tmp_path, replay_loop=True, upload_workers=2, upload_prestart=True)
    with live(s) as server:
        seen: list[tuple[str, bool]] = []

        def ok() -> bool:
            status = httpx.get(server.url + "/health", timeout=10).json()["status"]
            seen.append((status, uploads_of(server).ready))  # read after the answer
            return status == "ok"

        wait_for(ok, timeout=120, interval=0.02)
        pool = uploads_of(server)
        # every "ok" came with the pool warm, and no upload was needed to warm it
        assert all(ready for status, ready in seen if status == "ok")
        assert pool._warmed.value == 2 and pool.scheduled == 0 and len(pool_pids()) == 2
        r = httpx.post(
            server.url + "/scan",
            content=npy(qr_frame(240.0, 2, "M", PAYLOADS[1])),
            headers={"content-type": "application/x-npy"},
            timeout=60,
        )
    assert r.status_code == 200 and [c["text"] for c in r.json()["codes"]] == [PAYLOADS[1]]


def test_a_pool_never_started_is_ready_and_starts_on_first_use():
    pool = UploadPool(1, queue=0, timeout_s=60.0)
    try:
        assert pool.ready and pool._pool is None
    finally:
        pool.close()


def test_the_live_camera_is_busy_while_it_scans_anything_but_blank_frames():
    state = WorkerState()
    state.paths["full"] = 3  # before the watch began: counts for nothing
    activity = LiveActivity(state, hold_s=0.3)
    assert not activity.busy()
    state.paths["blank"] = 10
    assert not activity.busy()
    state.paths["tracked"] = 1
    assert activity.busy()
    wait_for(lambda: not activity.busy(), timeout=10, interval=0.02)  # nothing new for hold_s


def upload(pool: UploadPool, frame: np.ndarray) -> dict:
    async def never_gone() -> bool:
        return False

    return asyncio.run(
        pool.run(
            npy(frame),
            suffix=".npy",
            shape=frame.shape,
            camera=CAM,
            options=ScanOptions(),
            client_gone=never_gone,
        )
    )


def test_each_upload_runs_at_full_priority_while_the_camera_shows_nothing_and_yields_while_it_scans():
    state = WorkerState()
    pool = UploadPool(1, queue=0, timeout_s=60.0, live=state)
    pool.activity = LiveActivity(state, hold_s=0.5)
    frame = qr_frame(260.0, 2, "M", PAYLOADS[3])
    base = os.getpriority(os.PRIO_PROCESS, 0)
    idle = base if can_lower_niceness() else base + UPLOAD_NICENESS
    try:
        pool.start(CAM, ScanOptions())
        wait_for(lambda: pool.ready, timeout=120)
        (pid,) = pool_pids()
        state.paths["blank"] = 50  # the camera shows nothing
        first = upload(pool, frame)
        nice_idle = os.getpriority(os.PRIO_PROCESS, pid)
        state.paths["full"] = 1  # a code in view
        wait_for(lambda: pool._live_busy.value == 1, timeout=10, interval=0.02)
        second = upload(pool, frame)
        nice_busy = os.getpriority(os.PRIO_PROCESS, pid)
        wait_for(lambda: pool._live_busy.value == 0, timeout=10, interval=0.02)  # gone again
        upload(pool, frame)
        nice_after = os.getpriority(os.PRIO_PROCESS, pid)
        assert pool_pids() == [pid]  # one process throughout, started before the first upload
    finally:
        pool.close()
    assert [c["text"] for c in first["codes"]] == [c["text"] for c in second["codes"]] == [PAYLOADS[3]]
    assert (nice_idle, nice_busy, nice_after) == (idle, base + UPLOAD_NICENESS, idle)
