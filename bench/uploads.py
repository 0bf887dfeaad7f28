"""``POST /scan`` through the running service: the first upload after start, one client, four.

    .venv/bin/fzascan bench --protocol uploads [--quick]

``fzascan serve`` (paper-sim, 512 x 512) is started through
:mod:`bench.harness` and the bundled sample PNG (``service/samples/paper-sim-qr.png``) is
posted to it. Rows, each from a server of its own:

- **cold**: the service started, ``/health`` polled until ``ok``, then the first and second
  upload; once with ``FZASCAN_UPLOAD_PRESTART=false`` (the pool made on first use) and then
  with the upload pool started and warmed with the service (the default), back to back, so
  their ratio is measured under one load of the machine; the second server goes on to the
  rows of a camera showing nothing;
- **one client**: ``uploads`` posts one after another, p50 / p95 of the answer's time and
  the scans per second, the camera showing nothing (a replayed recording of noise alone at
  the sample's level) and showing a code (``--driver sim`` of
  ``service/samples/kiosk.scene.json``);
- **four clients**: as many posts from four threads at once: throughput, p50 and p95, the
  camera showing nothing and a code, and then the live stream's results per second beside
  them (from ``/health``'s frame counters).

Every figure is wall time at the client on loopback, on this machine under whatever else it
runs: compare rows of one run.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np

from fzascan.bench import harness
from fzascan.bench.common import machine
from fzascan.bench.registry import Context, Protocol

SAMPLES = harness.ROOT / "service" / "samples"
SAMPLE_PNG = SAMPLES / "paper-sim-qr.png"
CODE_SCENE = SAMPLES / "kiosk.scene.json"
BLANK_FRAMES = 8
CLIENTS = 4
#: the targets (this machine, medians): the first upload after start, one client's p50 and
#: p95 while the camera shows nothing, four clients' throughput and p95
TARGETS = {
    "first_ms": 500.0,
    "one_p50_ms": 100.0,
    "one_p95_ms": 200.0,
    "four_per_s": 10.0,
    "four_p95_ms": 600.0,
}


@dataclasses.dataclass(frozen=True)
class UploadsSize:
    """``uploads`` posts for one client and per client of four, in each camera state."""

    uploads: int
    stream_s: float = 10.0  # the DFM stream's length

    @property
    def frames(self) -> int:
        return 2 * 2 + 2 * self.uploads * (1 + CLIENTS) + 1


def _post(client: httpx.Client, url: str, body: bytes) -> tuple[float, int, list[str]]:
    t = time.perf_counter()
    r = client.post(url + "/scan", content=body, headers={"content-type": "image/png"}, timeout=120)
    ms = (time.perf_counter() - t) * 1e3
    texts = [c["text"] for c in r.json().get("codes", [])] if r.status_code == 200 else []
    return ms, r.status_code, texts


def _percentile(values: list[float], q: float) -> float:
    ordered = sorted(values)
    k = max(0, min(len(ordered) - 1, round(q * (len(ordered) - 1))))
    return ordered[k]


def _stats(
    times: list[float], *, statuses: list[int], texts: list[list[str]], wall_s: float
) -> dict[str, Any]:
    return {
        "uploads": len(times),
        "ok": sum(s == 200 for s in statuses),
        "decoded": sum(bool(t) for t in texts),
        "p50_ms": round(statistics.median(times), 1),
        "p95_ms": round(_percentile(times, 0.95), 1),
        "max_ms": round(max(times), 1),
        "per_s": round(len(times) / wall_s, 2),
    }


def blank_recording(root: Path, seed: int) -> Path:
    """A recording of frames with nothing before the camera: its noise at the sample's level."""
    from fzascan.drivers.frame_files import read_frame
    from fzascan.drivers.recording import RecordingWriter
    from fzascan.pipeline.optics import PRESETS

    sample = np.asarray(read_frame(SAMPLE_PNG), dtype=np.float64)
    rng = np.random.default_rng(seed)
    with RecordingWriter(root, PRESETS["paper-sim"]) as w:
        for i in range(BLANK_FRAMES):
            noise = rng.normal(sample.mean(), sample.std() / 10, sample.shape)
            w.add(np.clip(noise, 0, 4095).astype(np.uint16), i / 30.0)
    return root


def _server(source: Path, journal: Path, **settings: str) -> Any:
    """``fzascan serve`` of ``source`` (a recording, or a scene file for the simulator)."""
    env = {**harness.serve_env(journal), "FZASCAN_WEB": "false", **settings}
    driver = "sim" if source.suffix == ".json" else "replay"
    return harness.serve(source, env, driver=driver, ready=lambda h: h.get("status") == "ok", timeout_s=300.0)


def cold(scene: Path, tmp: Path, prestart: bool) -> dict[str, Any]:
    """Start to ``/health`` ok, then the first two uploads."""
    t = time.perf_counter()
    with _server(scene, tmp / f"cold-{prestart}.sqlite3", FZASCAN_UPLOAD_PRESTART=str(prestart).lower()) as s:
        return first_uploads(s, time.perf_counter() - t, prestart)


def first_uploads(s: Any, ready_s: float, prestart: bool) -> dict[str, Any]:
    """The first two uploads to a server that has just said ok, ``ready_s`` after its start."""
    body = SAMPLE_PNG.read_bytes()
    with httpx.Client() as client:
        first = _post(client, s.url, body)
        second = _post(client, s.url, body)
    return {
        "pool": "started with the service" if prestart else "made on first use",
        "start_to_ok_s": round(ready_s, 2),
        "first_ms": round(first[0], 1),
        "second_ms": round(second[0], 1),
        "status": [first[1], second[1]],
        "decoded": [bool(first[2]), bool(second[2])],
    }


def load(scene: Path, *, tmp: Path, uploads: int, camera: str) -> list[dict[str, Any]]:
    """One client, then four, against one warm server."""
    with _server(scene, tmp / f"load-{camera}.sqlite3") as s:
        return load_on(s, uploads, camera)


def load_on(s: Any, uploads: int, camera: str) -> list[dict[str, Any]]:
    """One client, then four, against the warm server ``s``."""
    body = SAMPLE_PNG.read_bytes()
    rows = []
    with httpx.Client() as client:
        _post(client, s.url, body)  # a connection and the pool's first answer
        times, statuses, texts = [], [], []
        t = time.perf_counter()
        for _ in range(uploads):
            ms, status, got = _post(client, s.url, body)
            times.append(ms)
            statuses.append(status)
            texts.append(got)
        rows.append(
            {
                "clients": 1,
                "camera": camera,
                **_stats(times, statuses=statuses, texts=texts, wall_s=time.perf_counter() - t),
            }
        )

    def one_client(_: int) -> list[tuple[float, int, list[str]]]:
        with httpx.Client() as c:
            return [_post(c, s.url, body) for _ in range(uploads)]

    before = s.health() or {}
    t = time.perf_counter()
    with concurrent.futures.ThreadPoolExecutor(CLIENTS) as pool:
        got_all = [r for rs in pool.map(one_client, range(CLIENTS)) for r in rs]
    wall_s = time.perf_counter() - t
    after = s.health() or {}
    row = _stats(
        [g[0] for g in got_all],
        statuses=[g[1] for g in got_all],
        texts=[g[2] for g in got_all],
        wall_s=wall_s,
    )
    scanned = after.get("worker", {}).get("frames_scanned", 0) - before.get("worker", {}).get(
        "frames_scanned", 0
    )
    rows.append({"clients": CLIENTS, "camera": camera, **row, "live_scans_per_s": round(scanned / wall_s, 1)})
    return rows


def _peak_rss_mb(pid: int) -> float | None:
    """``VmHWM`` of a live process (its resident memory's high-water mark), MB."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    for line in status.splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return None


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


def dfm_stream(tmp: Path, stream_s: float, seed: int) -> dict[str, Any]:
    """``fzascan serve --driver sim`` of a full DFM 37UX178 frame with one code at 30 fps for
    ``stream_s``, one DFM frame uploaded beside it: the service's and its upload processes'
    peak resident memory, and the live results per second."""
    from fzascan.bench.coldscan import dfm_frame
    from fzascan.drivers.frame_files import write_frame

    scene = {
        "camera": "dfm37ux178",
        "objects": [
            {
                "kind": "qr",
                "payload": "FZA-DFM-STREAM",
                "version": 3,
                "ecc": "M",
                "side_mm": 180,
                "distance_mm": 250,
            }
        ],
        "effects": [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}],
        "seed": seed,
        "fps": 30,
    }
    path = tmp / "dfm.scene.json"
    path.write_text(json.dumps(scene))
    upload = tmp / "dfm-upload.png"
    write_frame(upload, dfm_frame(seed)[0])
    with _server(path, tmp / "dfm.sqlite3") as s, httpx.Client() as client:
        before = s.health() or {}
        t = time.perf_counter()
        time.sleep(stream_s / 2)
        ms, status, texts = _post(client, s.url, upload.read_bytes())
        time.sleep(max(0.0, stream_s - (time.perf_counter() - t)))
        after = s.health() or {}
        wall_s = time.perf_counter() - t
        server_mb = _peak_rss_mb(s.proc.pid)
        children_mb = [m for m in map(_peak_rss_mb, _children(s.proc.pid)) if m is not None]
    scanned = after.get("worker", {}).get("frames_scanned", 0) - before.get("worker", {}).get(
        "frames_scanned", 0
    )
    return {
        "stream_s": round(wall_s, 1),
        "live_scans_per_s": round(scanned / wall_s, 1),
        "upload_ms": round(ms, 1),
        "upload_status": status,
        "upload_decoded": bool(texts),
        "server_peak_rss_mb": None if server_mb is None else round(server_mb, 1),
        "children_peak_rss_mb": [round(m, 1) for m in sorted(children_mb, reverse=True)],
        # an upper bound of the whole service's peak: each process's own peak, summed
        "total_peak_rss_mb_at_most": round((server_mb or 0.0) + sum(children_mb), 1),
    }


def run_uploads(ctx: Context, size: UploadsSize) -> dict[str, Any]:
    progress = ctx.progress(4, "server")
    rows: list[dict[str, Any]] = []
    colds = []
    with tempfile.TemporaryDirectory(prefix="fzascan-uploads-") as tmp_name:
        tmp = Path(tmp_name)
        blank = blank_recording(tmp / "blank", ctx.seed)
        try:
            # the two cold starts back to back (their ratio under one load); the one with the
            # pool started with the service then serves the rows of a camera showing nothing
            colds.append(cold(blank, tmp, prestart=False))
            progress.update()
            t = time.perf_counter()
            with _server(blank, tmp / "cold-true.sqlite3", FZASCAN_UPLOAD_PRESTART="true") as s:
                colds.insert(0, first_uploads(s, time.perf_counter() - t, prestart=True))
                rows += load_on(s, size.uploads, "nothing")
            progress.update()
            rows += load(CODE_SCENE, tmp=tmp, uploads=size.uploads, camera="a code")
            progress.update()
            dfm = dfm_stream(tmp, size.stream_s, ctx.seed)
            progress.update()
        finally:
            progress.close()
    return {
        "machine": machine(),
        "load_average": round(os.getloadavg()[0], 1),
        "size": dataclasses.asdict(size),
        "targets": TARGETS,
        "cold": colds,
        "rows": rows,
        "dfm_stream": dfm,
    }


def report_uploads(section: dict[str, Any]) -> list[str]:
    t = section["targets"]
    lines = [
        "## `POST /scan` through the running service",
        "",
        "`fzascan serve` (paper-sim 512 x 512) on loopback, the bundled sample PNG "
        f"posted; load average {section['load_average']:g} at the end. Targets: the first upload after "
        f"`/health` says ok within {t['first_ms']:g} ms; one client p50 / p95 <= {t['one_p50_ms']:g} / "
        f"{t['one_p95_ms']:g} ms while the camera shows nothing; four clients >= {t['four_per_s']:g} "
        f"scans/s at p95 <= {t['four_p95_ms']:g} ms.",
        "",
        "| upload pool | start to /health ok (s) | first upload (ms) | second (ms) | answered, decoded |",
        "|---|---|---|---|---|",
    ]
    for c in section["cold"]:
        lines.append(
            f"| {c['pool']} | {c['start_to_ok_s']:.1f} | {c['first_ms']:.0f} | {c['second_ms']:.0f} | "
            f"{c['status']}, {c['decoded']} |"
        )
    lines += [
        "",
        "| clients | camera shows | uploads (200, decoded) | p50 ms | p95 ms | max ms | scans/s | live scans/s beside |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in section["rows"]:
        live = r.get("live_scans_per_s")
        lines.append(
            f"| {r['clients']} | {r['camera']} | {r['uploads']} ({r['ok']}, {r['decoded']}) | {r['p50_ms']:.0f} | "
            f"{r['p95_ms']:.0f} | {r['max_ms']:.0f} | {r['per_s']:.2f} | {'' if live is None else live} |"
        )
    d = section.get("dfm_stream")
    if d is not None:
        children = ", ".join(f"{m:.0f}" for m in d["children_peak_rss_mb"]) or "none"
        lines += [
            "",
            f"DFM 37UX178 full sensor (`--driver sim`, one code, 30 fps) for {d['stream_s']:g} s with one DFM "
            f"frame uploaded beside it ({d['upload_status']}, {d['upload_ms']:.0f} ms, decoded: "
            f"{d['upload_decoded']}): {d['live_scans_per_s']:g} live scans/s; peak RSS of the service "
            f"{d['server_peak_rss_mb']} MB, of its upload processes {children} MB (at most "
            f"{d['total_peak_rss_mb_at_most']:.0f} MB together).",
        ]
    return lines


PROTOCOLS = (
    Protocol(
        "uploads",
        "POST /scan through fzascan serve: the first upload after start, one client's p50/p95, four clients'",
        run_uploads,
        report_uploads,
        quick=UploadsSize(8, 6.0),
        full=UploadsSize(40, 30.0),
        engine=False,
    ),
)


if __name__ == "__main__":
    from fzascan.bench.run import main

    raise SystemExit(main(["--out", "bench-out/uploads", "--protocol", "uploads", *sys.argv[1:]]))
