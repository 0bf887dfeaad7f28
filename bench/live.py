"""Camera-rate live scanning as a user sees it (issue 13's live benchmark).

    .venv/bin/python -m fzascan.bench.live [--quick] [--out DIR] [--seed N] [--recording NAME ...]
    .venv/bin/python -m fzascan.bench.live --two-codes [--out DIR] [--seed N]
    .venv/bin/fzascan bench --quick --protocol live

Scripted recordings of the scene simulator are replayed in real time through the real
service, ``fzascan serve --driver replay --no-web`` in a subprocess on 127.0.0.1 (live mode:
the newest frame wins, not ``FZASCAN_REPLAY_LOSSLESS``; ``FZASCAN_REPLAY_LOOP=false``; a
temporary journal; every other setting at its default), while a ``websockets`` client in this
process receives ``/ws/results``.

The script, at 30 fps: a blank scene 1 s; code A at 200 mm 1.5 s; A moving 200 -> 300 mm over
1.5 s; blank 0.5 s; code B at 320 mm 1.5 s; B replaced by code C at 160 mm 1.5 s (7.5 s,
225 frames). A quick run (``--quick``) follows :data:`QUICK_SCRIPT`: the same events, each
code in view 1 s instead of 1.5 (6 s, 180 frames), with 8 cold frames instead of 20.
Recordings:

paper-sim   512 x 512, 200 mm symbols, Gaussian noise at 25 dB against the fringe signal,
            12-bit, 16-bit PNG frames (what the replay reads today)
dfm         the DFM 37UX178's full 3072 x 2048 sensor, 180 mm symbols, the same noise and
            ADC, ``.npy`` frames so the replay is not bound by PNG decoding

Each distinct scene is rendered once without noise (``pipeline.sim.render_clean``; a moving
code once per ``move_step_frames`` frames, which the truth says) and every frame gets noise of
its own: ``gaussian_noise`` then ``quantize`` of ``pipeline.sim.effects`` in float32 ADU
(the same sums: sigma from the clean frame's variance, full scale at its maximum). A blank
frame is a uniform scene at the first code's mean level with that code's noise. Recordings
are cached under ``OUT/recordings`` by their parameters and seed. Every frame's truth carries
``frame_index`` and ``t_s``, which the service copies into its result.

Time zero is the capture of the recording's first frame (the replay starts when the worker
starts capturing; the service has no start signal, and says ``starting`` in ``/health`` while
it warms up): ``min(frame.captured_s - t_s)`` over the results, or, for results without
``frame.captured_s``, ``min(created_s - t_s - timings_ms.total)`` (marked "estimated"). A
code enters the view at time zero plus the ``t_s`` of the first frame whose truth holds it.
Reported per recording: time from each entry to the client's first result with that payload
(each, and the median); results per second of frames in which a code is in view (and of those
that decoded it); capture-to-client latency (receive wall time minus ``frame.captured_s``)
p50/p95 over results sent live (not the backlog of a late connect); frames scanned (results /
frames delivered) and dropped (``/health``); each result's distance error against its frame's
truth; codes missed and decoded wrong; results by live path; the server's CPU use (user +
system of ``/proc/PID/stat``, child processes included, over the recording's span) and the
whole machine's. Also the cold ``fzascan scan`` figure: the median over fresh 512 x 512
frames, no hint, per stage, in this process after a warm-up scan (and a few of the DFM
recording's frames).

Prints the table of issue 13 (measure | value | target) and writes ``results.json`` and
``report.md``.

``--two-codes`` replays only a recording of two codes side by side at two depths (issue 16:
180 and 300 mm; blank 1 s, both codes 10 s, blank 0.5 s) and reports, besides the figures
above, how soon every code's result carries its own distance (the per-code measurement runs
off the critical path), how many results keep it, and each code's error against its own
truth beside the error each would have had at the frame's one distance; it writes
``two_codes.json`` and ``two_codes.md``. The figures depend on what else the machine runs: results carry the load.
"""

from __future__ import annotations

import argparse
import asyncio
import concurrent.futures
import contextlib
import dataclasses
import hashlib
import json
import math
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import websockets

from fzascan.bench import harness
from fzascan.bench.common import NOISE, machine
from fzascan.bench.harness import free_port, get_health  # noqa: F401  (importable from here, as before)
from fzascan.bench.registry import Context, Protocol
from fzascan.drivers.frame_files import read_frame, write_frame
from fzascan.drivers.recording import FORMAT, MANIFEST, read_recording
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, SceneObject, qr_scene, render, render_clean

ROOT = Path(__file__).resolve().parents[1]
#: Seeds of this benchmark's own (offset by ``--seed``), apart from the tests' and the other
#: benchmarks'.
SEED_BASE = 913_000
GENERATOR_VERSION = 1  # bump when the frames a spec makes change: the cache key includes it
SNR_DB = 25.0  # bench.core's NOISE: Gaussian at 25 dB against the fringe signal, 12-bit
BITS = 12
EXPOSURE = 0.9  # quantize's default: full scale at 90 % of the code range

TARGETS = {
    "entry_to_result_ms": 150.0,
    "results_per_s": 20.0,
    "latency_p50_ms": 100.0,
    "cold_scan_ms": 100.0,
    "dfm_results_per_s": 10.0,
    "dfm_entry_to_result_ms": 300.0,
}


@dataclasses.dataclass(frozen=True)
class Segment:
    """A stretch of the script: ``code`` None is a blank scene; a code moves linearly from
    ``z_start_mm`` to ``z_end_mm``."""

    duration_s: float
    code: str | None = None
    z_start_mm: float = 0.0
    z_end_mm: float | None = None
    version: int = 3

    @property
    def moving(self) -> bool:
        return self.code is not None and self.z_end_mm is not None and self.z_end_mm != self.z_start_mm


SCRIPT: tuple[Segment, ...] = (
    Segment(1.0),
    Segment(1.5, "A", 200.0, version=3),
    Segment(1.5, "A", 200.0, 300.0, version=3),
    Segment(0.5),
    Segment(1.5, "B", 320.0, version=2),
    Segment(1.5, "C", 160.0, version=4),
)


@dataclasses.dataclass(frozen=True)
class RecordingSpec:
    name: str
    camera: str
    side_mm: float
    file_suffix: str  # ".png" or ".npy"
    segments: tuple[Segment, ...] = SCRIPT
    fps: float = 30.0
    move_step_frames: int = 1  # a moving code is rendered anew every this many frames

    def key(self, seed: int) -> str:
        spec = {
            **dataclasses.asdict(self),
            "seed": seed,
            "snr_db": SNR_DB,
            "bits": BITS,
            "generator": GENERATOR_VERSION,
        }
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]


#: The quick run's script: every event of :data:`SCRIPT` (the blank lead-in, a code entering,
#: moving 200 -> 300 mm at the same speed, leaving, a code replaced by another), the codes
#: staying 1 s instead of 1.5 s (6 s, 180 frames): enough for several results of each at
#: camera rate, and a quarter less to replay, and to render on the full sensor.
QUICK_SCRIPT: tuple[Segment, ...] = (
    Segment(1.0),
    Segment(1.0, "A", 200.0, version=3),
    Segment(1.5, "A", 200.0, 300.0, version=3),
    Segment(0.5),
    Segment(1.0, "B", 320.0, version=2),
    Segment(1.0, "C", 160.0, version=4),
)

SPECS = {
    "paper-sim": RecordingSpec("paper-sim", "paper-sim", 200.0, ".png"),
    # a full-sensor render costs ~1-2 s here: the moving code steps every 9 frames (0.3 s, ~17 mm)
    "dfm": RecordingSpec("dfm", "dfm37ux178", 180.0, ".npy", move_step_frames=9),
}


def specs(quick: bool) -> dict[str, RecordingSpec]:
    """The recordings of a run: :data:`SPECS`, with :data:`QUICK_SCRIPT` in a quick one."""
    if not quick:
        return SPECS
    return {name: dataclasses.replace(spec, segments=QUICK_SCRIPT) for name, spec in SPECS.items()}


def payload_of(code: str, seed: int) -> str:
    return f"LIVE-{code}-{seed}"


# -- recordings ------------------------------------------------------------------------------
def noisy_frame(clean_adu: npt.NDArray[np.float32], sigma_adu: float, rng: np.random.Generator) -> np.ndarray:
    """``quantize(gaussian_noise(clean))`` in ADU: ``clip(rint(clean + sigma N(0, 1)), 0, 2^bits - 1)``."""
    noise = rng.standard_normal(clean_adu.shape, dtype=np.float32)
    noise *= np.float32(sigma_adu)
    noise += clean_adu
    np.rint(noise, out=noise)
    np.clip(noise, 0.0, float(2**BITS - 1), out=noise)
    return noise.astype(np.uint16)


def clean_adu(
    camera: str, payload: str, z_mm: float, version: int, side_mm: float
) -> tuple[np.ndarray, float]:
    """The noise-free frame in ADU and the noise sigma in ADU, as ``gaussian_noise`` at
    :data:`SNR_DB` followed by ``quantize`` would make them (full scale: the clean maximum)."""
    scene = qr_scene(payload, z_mm, version, "M", side_mm, camera, NOISE, 0)
    frame, _ = render_clean(scene)
    full = float(np.max(frame))
    scale = EXPOSURE * (2**BITS - 1) / full
    sigma = math.sqrt(float(np.var(frame)) / 10.0 ** (SNR_DB / 10.0))
    return (frame * scale).astype(np.float32), sigma * scale


def plan(spec: RecordingSpec) -> list[dict[str, Any]]:
    """One entry per frame: time, segment, code and the distance its render shows."""
    frames: list[dict[str, Any]] = []
    for s_index, seg in enumerate(spec.segments):
        n = round(seg.duration_s * spec.fps)
        for j in range(n):
            z: float | None = None
            if seg.code is not None:
                z = seg.z_start_mm
                if seg.moving and seg.z_end_mm is not None and n > 1:
                    shown = spec.move_step_frames * (j // spec.move_step_frames)
                    z = seg.z_start_mm + (seg.z_end_mm - seg.z_start_mm) * shown / (n - 1)
            i = len(frames)
            frames.append(
                {"index": i, "t_s": i / spec.fps, "segment": s_index, "code": seg.code, "z_mm": z, "seg": seg}
            )
    return frames


def make_recording(spec: RecordingSpec, seed: int, cache_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The recording of ``spec`` and ``seed`` (made, or found in ``cache_dir``) and how it was made."""
    dest = cache_dir / f"{spec.name}-{seed}-{spec.key(seed)}"
    if (dest / MANIFEST).exists() and (dest / "script.json").exists():
        with contextlib.suppress(ValueError, OSError):
            read_recording(dest)
            info = json.loads((dest / "script.json").read_text())
            info["cached"] = True
            return dest, info
    t0 = time.perf_counter()
    partial = dest.with_name(dest.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    frames = plan(spec)
    renders: dict[tuple[str, float], tuple[np.ndarray, float]] = {}
    for f in frames:
        if f["code"] is not None and (f["code"], f["z_mm"]) not in renders:
            renders[(f["code"], f["z_mm"])] = clean_adu(
                spec.camera, payload_of(f["code"], seed), f["z_mm"], f["seg"].version, spec.side_mm
            )
    render_s = time.perf_counter() - t0
    first = next(iter(renders.values()))
    blank = (np.full_like(first[0], float(np.mean(first[0]))), first[1])

    def write(f: dict[str, Any]) -> str:
        # each frame's noise from its own generator (seed, index): the same bits in any order,
        # and numpy fills the arrays without the GIL, so frames are made on every core
        adu, sigma = blank if f["code"] is None else renders[(f["code"], f["z_mm"])]
        name = f"{f['index']:06d}{spec.file_suffix}"
        write_frame(partial / name, noisy_frame(adu, sigma, np.random.default_rng([seed, f["index"]])))
        return name

    with concurrent.futures.ThreadPoolExecutor(max(1, len(os.sched_getaffinity(0)))) as pool:
        names = list(pool.map(write, frames))
    entries = []
    for f, name in zip(frames, names, strict=True):
        code = f["code"]
        truth = {
            "frame_index": f["index"],
            "t_s": f["t_s"],
            "segment": f["segment"],
            "codes": [] if code is None else [payload_of(code, seed)],
            "labels": [] if code is None else [code],
            "distance_mm": f["z_mm"],
            "distances_mm": [] if code is None else [f["z_mm"]],
        }
        entries.append({"file": name, "timestamp_s": f["t_s"], "truth": truth})
    camera = PRESETS[spec.camera]
    manifest = {"format": FORMAT, "camera": camera.to_dict(), "frames": entries}
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=1))
    info = {
        "spec": {**dataclasses.asdict(spec), "snr_db": SNR_DB, "bits": BITS},
        "seed": seed,
        "frames": len(entries),
        "duration_s": len(entries) / spec.fps,
        "shape": list(camera.shape),
        "distinct_renders": len(renders),
        "render_s": render_s,
        "generate_s": time.perf_counter() - t0,
        "bytes": sum(p.stat().st_size for p in partial.iterdir()),
    }
    (partial / "script.json").write_text(json.dumps(info, indent=1))
    shutil.rmtree(dest, ignore_errors=True)
    partial.rename(dest)
    read_recording(dest)  # the replay's own reader accepts it
    return dest, {**info, "cached": False}


# -- the server and the client ---------------------------------------------------------------
CLOCK_TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")


def _stat_fields(pid: int | str) -> list[str]:
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2 :].split()  # the name may hold spaces


def process_cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads), with those of its live
    descendants (scan processes, if the service uses any) and of the children it reaped."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                parents[int(entry.name)] = int(_stat_fields(entry.name)[1])
    tree, frontier = {pid}, [pid]
    while frontier:
        parent = frontier.pop()
        for child, ppid in parents.items():
            if ppid == parent and child not in tree:
                tree.add(child)
                frontier.append(child)
    total = 0
    for p in tree:
        with contextlib.suppress(OSError, IndexError, ValueError):
            f = _stat_fields(p)
            total += int(f[11]) + int(f[12]) + (int(f[13]) + int(f[14]) if p == pid else 0)
    return total * CLOCK_TICK_S


def machine_busy_s() -> float:
    """CPU seconds the whole machine spent busy (all cores, /proc/stat's first line)."""
    with open("/proc/stat") as f:
        parts = [int(v) for v in f.readline().split()[1:]]
    idle = parts[3] + (parts[4] if len(parts) > 4 else 0)
    return (sum(parts[:8]) - idle) * CLOCK_TICK_S


@dataclasses.dataclass
class Capture:
    """What one replay gave: the messages as received, health and CPU samples."""

    messages: list[tuple[float, dict[str, Any]]] = dataclasses.field(default_factory=list)
    connected_s: float = math.nan
    spawned_s: float = math.nan
    statuses: dict[str, float] = dataclasses.field(default_factory=dict)
    health: dict[str, Any] | None = None
    samples: list[tuple[float, float, float]] = dataclasses.field(
        default_factory=list
    )  # wall, server, machine
    end_reason: str = ""
    loadavg_start: tuple[float, float, float] = (0.0, 0.0, 0.0)
    loadavg_end: tuple[float, float, float] = (0.0, 0.0, 0.0)


async def _connect(url: str, proc: subprocess.Popen[bytes], deadline: float) -> Any:
    while True:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode} before accepting clients")
        try:
            return await websockets.connect(url, max_size=2**26, open_timeout=5)
        except (OSError, websockets.exceptions.InvalidHandshake, TimeoutError):
            if time.monotonic() > deadline:
                raise RuntimeError("the server did not accept a websocket client within 120 s") from None
            await asyncio.sleep(0.02)


def _poll(port: int, pid: int) -> tuple[dict[str, Any] | None, float, float, float]:
    """``/health``, then the wall time and the CPU counters (in a thread: the /proc scan must
    not delay the event loop's receive timestamps)."""
    health = get_health(port)
    return health, time.time(), process_cpu_s(pid), machine_busy_s()


async def _session(port: int, proc: subprocess.Popen[bytes], duration_s: float) -> Capture:
    cap = Capture(loadavg_start=os.getloadavg())
    ws = await _connect(f"ws://127.0.0.1:{port}/ws/results?after=0", proc, time.monotonic() + 120)
    cap.connected_s = time.time()
    last_message = [time.monotonic()]

    async def receive() -> None:
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            async for text in ws:
                received = time.time()
                cap.messages.append((received, json.loads(text)))
                last_message[0] = time.monotonic()

    receiver = asyncio.create_task(receive())
    hard_deadline = time.monotonic() + duration_s + 120.0
    try:
        while True:
            health, now, server_cpu, machine_cpu = await asyncio.to_thread(_poll, port, proc.pid)
            cap.samples.append((now, server_cpu, machine_cpu))
            if health is not None:
                cap.health = health
                cap.statuses.setdefault(str(health.get("status")), now)
                w = health.get("worker", {})
                last_id = health.get("last_result_id") or 0
                got = max((m.get("id") or 0 for _, m in cap.messages), default=0)
                settled = w.get("frames_captured", 0) <= (
                    w.get("frames_scanned", 0) + w.get("frames_dropped", 0) + w.get("scan_errors", 0)
                )
                idle = time.monotonic() - last_message[0]
                if w.get("state") == "ended" and got >= last_id and ((settled and idle > 1.0) or idle > 5.0):
                    cap.end_reason = "replay ended, every result received"
                    break
            if proc.poll() is not None:
                cap.end_reason = f"server exited ({proc.returncode})"
                break
            if receiver.done():
                cap.end_reason = "websocket closed by the server"
                break
            if time.monotonic() > hard_deadline:
                cap.end_reason = "timed out waiting for the replay to end"
                break
            await asyncio.sleep(0.2)
    finally:
        await ws.close()
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await receiver
    cap.loadavg_end = os.getloadavg()
    return cap


def replay(recording: Path, duration_s: float, work: Path) -> tuple[Capture, dict[str, Any]]:
    """Serve ``recording`` live in a subprocess and receive every result by websocket."""
    defaults = {k: v for k, v in os.environ.items() if not k.startswith("FZASCAN_")}  # defaults only
    env = harness.serve_env(
        work / "journal.sqlite3", defaults, FZASCAN_REPLAY_LOOP="false", FZASCAN_REPLAY_LOSSLESS="false"
    )
    log_path = work / "serve.log"
    with open(log_path, "wb") as log:
        spawned = time.time()
        server = harness.start(recording, env, "--no-web", driver="replay", log=log)
        cmd, port, proc = server.cmd, server.port, server.proc
        try:
            cap = asyncio.run(_session(port, proc, duration_s))
            cap.spawned_s = spawned
        except BaseException:
            tail = log_path.read_text(errors="replace")[-2000:]
            print(f"bench.live: the server's log ends:\n{tail}", file=sys.stderr)
            raise
        finally:
            harness.stop(proc)
    settings = {
        "command": " ".join(["fzascan", *cmd[3:]]),
        "env": {k: v for k, v in env.items() if k.startswith("FZASCAN_") and k != "FZASCAN_JOURNAL_PATH"},
    }
    return cap, settings


# -- analysis --------------------------------------------------------------------------------
def _pct(values: Sequence[float], q: float) -> float:
    return float(np.percentile(values, q)) if values else math.nan


def _median(values: Sequence[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


def entries_of(truths: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Every run of frames in which a payload is in view: its first frame and the first after."""
    entries: list[dict[str, Any]] = []
    open_: dict[str, dict[str, Any]] = {}
    for i, t in enumerate(truths):
        codes = dict(zip(t.get("codes", []), t.get("labels", t.get("codes", [])), strict=False))
        for payload in list(open_):
            if payload not in codes:
                open_.pop(payload)["exit"] = i
        for payload, label in codes.items():
            if payload not in open_:
                e = {"payload": payload, "label": label, "enter": i, "exit": len(truths)}
                e["t_enter_s"] = t["t_s"]
                e["z_enter_mm"] = t.get("distance_mm")
                open_[payload] = e
                entries.append(e)
    return entries


def analyse(
    cap: Capture, truths: Sequence[dict[str, Any]], fps: float, recording_duration_s: float
) -> dict[str, Any]:
    """The issue's figures from one replay's messages and the recording's truth."""
    msgs = []
    for received, rec in cap.messages:
        truth = rec.get("truth") or {}
        index = truth.get("frame_index")
        if not isinstance(index, int) or not 0 <= index < len(truths):
            continue  # not a frame of this recording
        captured = (rec.get("frame") or {}).get("captured_s")
        msgs.append(
            {
                "recv_s": received,
                "index": index,
                "t_s": truths[index]["t_s"],
                "captured_s": captured if isinstance(captured, (int, float)) else None,
                "created_s": rec.get("created_s"),
                "texts": [c.get("text") for c in rec.get("codes", [])],
                "distance_mm": rec.get("distance_mm"),
                "distance_source": rec.get("distance_source"),
                "latency_ms": rec.get("latency_ms"),
                "scan_ms": (rec.get("timings_ms") or {}).get("total"),
                "timings_ms": rec.get("timings_ms") or {},
                "path": str((rec.get("live") or {}).get("path", "scan")),
                "id": rec.get("id"),
            }
        )
    if not msgs:
        return {"results_received": 0, "error": f"no result of this recording arrived ({cap.end_reason})"}
    with_capture = [m for m in msgs if m["captured_s"] is not None]
    if with_capture:
        t0 = min(m["captured_s"] - m["t_s"] for m in with_capture)
        clock = "frame.captured_s"
    else:
        t0 = min(m["created_s"] - m["t_s"] - (m["scan_ms"] or 0.0) / 1e3 for m in msgs)
        clock = "estimated from created_s - timings_ms.total"
    for m in msgs:
        captured = m["captured_s"] if m["captured_s"] is not None else t0 + m["t_s"]
        m["capture_lag_ms"] = 1e3 * (captured - (t0 + m["t_s"]))
        m["latency_client_ms"] = 1e3 * (m["recv_s"] - captured)
        m["live"] = m["created_s"] is None or m["created_s"] >= cap.connected_s
    live = [m for m in msgs if m["live"]]

    entries = entries_of(truths)
    labels = {e["payload"]: e["label"] for e in entries}
    for e in entries:
        hits = [m for m in msgs if m["index"] >= e["enter"] and e["payload"] in m["texts"]]
        first = min(hits, key=lambda m: m["recv_s"], default=None)
        enter_wall = t0 + e["t_enter_s"]
        e["client_connected_late"] = bool(cap.connected_s > enter_wall)
        e["time_to_first_result_ms"] = None if first is None else 1e3 * (first["recv_s"] - enter_wall)
        e["first_result_frame"] = None if first is None else first["index"]
        e["first_result_in_view"] = None if first is None else first["index"] < e["exit"]
        z_first = None if first is None else truths[first["index"]].get("distance_mm")
        e["first_result_distance_error_pct"] = (
            100.0 * (first["distance_mm"] - z_first) / z_first
            if first is not None and z_first and isinstance(first["distance_mm"], (int, float))
            else None
        )
        in_view = [m for m in msgs if e["enter"] <= m["index"] < e["exit"]]
        seconds = (e["exit"] - e["enter"]) / fps
        e["in_view_s"] = seconds
        e["results"] = len(in_view)
        e["results_decoded"] = sum(e["payload"] in m["texts"] for m in in_view)
        e["results_per_s"] = len(in_view) / seconds
        e["decoded_per_s"] = e["results_decoded"] / seconds
    timed = [
        e["time_to_first_result_ms"]
        for e in entries
        if e["time_to_first_result_ms"] is not None and not e["client_connected_late"]
    ]
    in_view_s = sum(e["in_view_s"] for e in entries)
    in_view_msgs = [m for m in msgs if truths[m["index"]].get("codes")]

    wrong = []
    for m in msgs:
        for text in m["texts"]:
            if text not in truths[m["index"]].get("codes", []):
                wrong.append(
                    {"frame": m["index"], "text_sha256": hashlib.sha256(str(text).encode()).hexdigest()[:12]}
                )
    distance_rows = []
    for m in in_view_msgs:
        z_true = truths[m["index"]].get("distance_mm")
        if z_true and isinstance(m["distance_mm"], (int, float)):
            distance_rows.append(
                {
                    "frame": m["index"],
                    "decoded": bool(set(m["texts"]) & set(truths[m["index"]]["codes"])),
                    "distance_mm": m["distance_mm"],
                    "truth_mm": z_true,
                    "error_pct": 100.0 * (m["distance_mm"] - z_true) / z_true,
                    "distance_source": m["distance_source"],
                }
            )
    decoded_err = [r["error_pct"] for r in distance_rows if r["decoded"]]
    by_source: dict[str, list[float]] = {}
    for r in distance_rows:
        if r["decoded"]:
            by_source.setdefault(str(r["distance_source"]), []).append(abs(r["error_pct"]))

    h = cap.health or {}
    worker = h.get("worker", {})
    driver = h.get("driver", {})
    delivered = driver.get("delivered") or worker.get("frames_captured") or len(truths)
    lat = [m["latency_client_ms"] for m in live]
    journaled = [m["latency_ms"] for m in live if isinstance(m["latency_ms"], (int, float))]
    span = [s for s in cap.samples if t0 <= s[0] <= t0 + recording_duration_s]
    if len(span) >= 2:
        wall = span[-1][0] - span[0][0]
        server_cores = (span[-1][1] - span[0][1]) / wall
        machine_cores = (span[-1][2] - span[0][2]) / wall
    else:
        server_cores = machine_cores = math.nan
    stages = sorted({k for m in msgs for k in m["timings_ms"]})
    paths: dict[str, list[dict[str, Any]]] = {}
    for m in msgs:
        paths.setdefault(m["path"], []).append(m)
    return {
        "results_received": len(msgs),
        "results_live": len(live),
        "results_backlog": len(msgs) - len(live),
        "clock": clock,
        "client_connected_after_first_capture_s": cap.connected_s - t0,
        "server_start_to_first_capture_s": t0 - cap.spawned_s,
        "capture_lag_ms_p50_max": [
            _median([m["capture_lag_ms"] for m in msgs]),
            max(m["capture_lag_ms"] for m in msgs),
        ],
        "entries": [{k: v for k, v in e.items() if k != "payload"} for e in entries],
        "entry_to_first_result_ms_median": _median(timed),
        "entries_timed": len(timed),
        "codes_missed": sum(e["time_to_first_result_ms"] is None for e in entries),
        "decoded_wrong": len(wrong),
        "wrong": wrong,
        "results_per_s_in_view": len(in_view_msgs) / in_view_s if in_view_s else math.nan,
        "decoded_per_s_in_view": sum(e["results_decoded"] for e in entries) / in_view_s
        if in_view_s
        else math.nan,
        "in_view_results_decoded_pct": 100.0
        * sum(e["results_decoded"] for e in entries)
        / max(1, len(in_view_msgs)),
        "latency_ms": {"p50": _pct(lat, 50), "p95": _pct(lat, 95), "max": max(lat, default=math.nan)},
        "latency_source": "frame.captured_s" if with_capture else "replay schedule (no frame.captured_s)",
        "latency_journaled_ms_p50": _median(journaled) if journaled else None,
        "frames_recorded": len(truths),
        "frames_delivered": delivered,
        "frames_scanned_pct": 100.0 * len(msgs) / delivered if delivered else math.nan,
        "frames_dropped": worker.get("frames_dropped"),
        "driver_dropped": driver.get("dropped"),
        "scan_errors": worker.get("scan_errors"),
        "last_error": worker.get("last_error"),
        "health_final": {
            "status": h.get("status"),
            **{k: worker.get(k) for k in ("frames_captured", "frames_scanned")},
        },
        "statuses_seen": sorted(cap.statuses, key=lambda s: cap.statuses[s]),
        # when /health first said each status, seconds after the first capture (0.2 s polls)
        "status_first_seen_after_t0_s": {k: round(v - t0, 3) for k, v in cap.statuses.items()},
        "distance_errors": distance_rows,
        # every result in receive order: frame, seconds after time zero, path, what it read
        "timeline": [
            {
                "frame": m["index"],
                "recv_after_t0_s": round(m["recv_s"] - t0, 4),
                "latency_ms": round(m["latency_client_ms"], 1),
                "scan_ms": m["scan_ms"],
                "path": m["path"],
                "read": [labels.get(t, "?") for t in m["texts"]],
                "truth": truths[m["index"]].get("labels", []),
                "distance_mm": m["distance_mm"],
                "distance_source": m["distance_source"],
            }
            for m in sorted(msgs, key=lambda m: m["recv_s"])
        ],
        "distance_error_pct": {
            "decoded_results": len(decoded_err),
            "mean_abs": float(np.mean(np.abs(decoded_err))) if decoded_err else math.nan,
            "median_signed": _median(decoded_err),
            "max_abs": float(np.max(np.abs(decoded_err))) if decoded_err else math.nan,
            "by_source_mean_abs": {k: float(np.mean(v)) for k, v in by_source.items()},
        },
        "scan_ms_median": {
            s: _median([m["timings_ms"][s] for m in msgs if s in m["timings_ms"]]) for s in stages
        },
        "scan_stage_results_pct": {
            s: 100.0 * sum(s in m["timings_ms"] for m in msgs) / len(msgs) for s in stages
        },
        "paths": {
            p: {
                "results": len(ms),
                "in_view": sum(bool(truths[m["index"]].get("codes")) for m in ms),
                "scan_ms_median": _median([m["scan_ms"] for m in ms if m["scan_ms"] is not None]),
            }
            for p, ms in sorted(paths.items(), key=lambda kv: -len(kv[1]))
        },
        "server_cpu_cores": server_cores,
        "machine_cpu_cores_busy": machine_cores,
        "loadavg_start_end": [cap.loadavg_start[0], cap.loadavg_end[0]],
        "end_reason": cap.end_reason,
    }


# -- cold scans ------------------------------------------------------------------------------
def _stage_medians(rows: list[dict[str, float]]) -> dict[str, float]:
    keys = sorted({k for r in rows for k in r})
    return {k: _median([r[k] for r in rows if k in r]) for k in keys}


def cold_scans(frames: int, seed: int) -> dict[str, Any]:
    """``fzascan scan``'s figure: fresh 512 x 512 frames, no hint, after one warm-up scan."""
    cam = PRESETS["paper-sim"]
    options = ScanOptions()  # the command's defaults
    warm = render(qr_scene("LIVE-WARM", 250.0, 3, "M", 200.0, "paper-sim", NOISE, seed))[0]
    scan(warm, cam, options)
    rows, ok, err = [], [], []
    for i in range(frames):
        z = 150.0 + 200.0 * ((i * 7) % frames) / max(1, frames - 1)
        version = 1 + i % 6
        payload = f"COLD-{i}-{seed % 1000}"
        frame = render(qr_scene(payload, z, version, "M", 200.0, "paper-sim", NOISE, seed + 1 + i))[0]
        r = scan(frame, cam, options)
        rows.append(r.timings_ms)
        ok.append(payload in [c.text for c in r.codes])
        err.append(abs(r.distance_mm - z) / z)
    total = [r["total"] for r in rows]
    return {
        "frames": frames,
        "shape": list(cam.shape),
        "total_ms_median": _median(total),
        "total_ms_min_max": [min(total), max(total)],
        "stages_ms_median": _stage_medians(rows),
        "recognition_pct": 100.0 * float(np.mean(ok)),
        "distance_error_mean_pct": 100.0 * float(np.mean(err)),
    }


def cold_scans_recording(recording: Path, truths: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Cold scans of one frame per distinct code position of a recording (no hint)."""
    rec = read_recording(recording)
    picks: list[int] = []
    seen: set[tuple[Any, ...]] = set()
    for i, t in enumerate(truths):
        key = (tuple(t.get("codes", [])), t.get("segment"))
        if t.get("codes") and key not in seen:
            seen.add(key)
            picks.append(i + 3)  # a few frames into the segment
    options = ScanOptions()
    scan(read_frame(rec.root / rec.frames[0].file), rec.camera, options)  # warm-up (blank)
    rows, ok = [], []
    for i in picks:
        r = scan(rec.read(i), rec.camera, options)
        rows.append(r.timings_ms)
        ok.append(set(truths[i]["codes"]) <= {c.text for c in r.codes})
    total = [r["total"] for r in rows]
    return {
        "frames": len(rows),
        "shape": list(rec.camera.shape),
        "total_ms_median": _median(total),
        "total_ms_min_max": [min(total), max(total)],
        "stages_ms_median": _stage_medians(rows),
        "recognition_pct": 100.0 * float(np.mean(ok)),
    }


# -- several codes at several depths (issue 16) -------------------------------------------------
#: The two-code recording: two 120 mm codes side by side (their centres 140 mm apart), the near
#: one on the left; a blank scene, both codes, a blank scene, at 30 fps.
TWO_CODES_MM = (180.0, 300.0)
TWO_CODES_SIDE_MM = 120.0
TWO_CODES_SCRIPT_S = (1.0, 10.0, 0.5)  # blank, both codes, blank
TWO_CODES_FPS = 30.0


def two_code_scene(seed: int) -> Scene:
    """The two codes' scene (payloads of this seed; the noise is added per frame)."""
    (near, far), side = TWO_CODES_MM, TWO_CODES_SIDE_MM
    objects = (
        SceneObject("qr", near, side, (-70.0, 0.0), payload=payload_of("NEAR", seed), version=2),
        SceneObject("qr", far, side, (70.0, 5.0), payload=payload_of("FAR", seed), version=2, ecc="Q"),
    )
    return Scene(PRESETS["paper-sim"], objects, tuple(NOISE), 0)


def make_two_code_recording(seed: int, cache_dir: Path) -> tuple[Path, dict[str, Any]]:
    """The two-code recording of ``seed`` (made, or found in ``cache_dir``): one clean render,
    every frame with noise of its own as :func:`make_recording` adds it (PNG frames)."""
    spec = {
        "codes_mm": TWO_CODES_MM,
        "side_mm": TWO_CODES_SIDE_MM,
        "script_s": TWO_CODES_SCRIPT_S,
        "fps": TWO_CODES_FPS,
        "seed": seed,
        "snr_db": SNR_DB,
        "bits": BITS,
        "generator": GENERATOR_VERSION,
    }
    key = hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()[:12]
    dest = cache_dir / f"two-codes-{seed}-{key}"
    if (dest / MANIFEST).exists() and (dest / "script.json").exists():
        with contextlib.suppress(ValueError, OSError):
            read_recording(dest)
            return dest, {**json.loads((dest / "script.json").read_text()), "cached": True}
    t0 = time.perf_counter()
    partial = dest.with_name(dest.name + ".partial")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    scene = two_code_scene(seed)
    clean, _ = render_clean(scene)
    scale = EXPOSURE * (2**BITS - 1) / float(np.max(clean))
    sigma = math.sqrt(float(np.var(clean)) / 10.0 ** (SNR_DB / 10.0)) * scale
    adu = (clean * scale).astype(np.float32)
    blank = np.full_like(adu, float(np.mean(adu)))
    payloads = [str(o.payload) for o in scene.objects]
    blank_s, codes_s, _ = TWO_CODES_SCRIPT_S
    n = round(sum(TWO_CODES_SCRIPT_S) * TWO_CODES_FPS)
    entries = []
    for i in range(n):
        t_s = i / TWO_CODES_FPS
        shown = blank_s <= t_s < blank_s + codes_s
        name = f"{i:06d}.png"
        write_frame(
            partial / name, noisy_frame(adu if shown else blank, sigma, np.random.default_rng([seed, i]))
        )
        truth = {
            "frame_index": i,
            "t_s": t_s,
            "codes": payloads if shown else [],
            "labels": ["NEAR", "FAR"] if shown else [],
            "distance_mm": min(TWO_CODES_MM) if shown else None,  # the frame's: the nearest code's
            "distances_mm": list(TWO_CODES_MM) if shown else [],
        }
        entries.append({"file": name, "timestamp_s": t_s, "truth": truth})
    camera = PRESETS["paper-sim"]
    manifest = {"format": FORMAT, "camera": camera.to_dict(), "frames": entries}
    (partial / MANIFEST).write_text(json.dumps(manifest, indent=1))
    info = {"spec": spec, "frames": n, "duration_s": n / TWO_CODES_FPS, "shape": list(camera.shape)}
    info["generate_s"] = time.perf_counter() - t0
    (partial / "script.json").write_text(json.dumps(info, indent=1))
    shutil.rmtree(dest, ignore_errors=True)
    partial.rename(dest)
    read_recording(dest)
    return dest, {**info, "cached": False}


def per_code_figures(cap: Capture, truths: Sequence[dict[str, Any]], t0: float) -> dict[str, Any]:
    """What each code's results say while several codes are in view: how soon every code
    carries its own distance, how often, and its error against the code's own truth (and
    what the frame's one distance would have given each code instead)."""
    rows: list[dict[str, Any]] = []
    for received, rec in cap.messages:
        index = (rec.get("truth") or {}).get("frame_index")
        if not isinstance(index, int) or not 0 <= index < len(truths) or len(truths[index]["codes"]) < 2:
            continue
        truth = dict(zip(truths[index]["codes"], truths[index]["distances_mm"], strict=True))
        codes = {c.get("text"): c for c in rec.get("codes", [])}
        own = {t: codes[t].get("distance_mm") for t in truth if t in codes}
        rows.append(
            {
                "recv_after_t0_s": received - t0,
                "decoded": sorted(t for t in truth if t in codes),
                "own_pct": {
                    t: 100.0 * (d - truth[t]) / truth[t]
                    for t, d in own.items()
                    if isinstance(d, (int, float))
                },
                "frame_pct": {
                    t: 100.0 * (float(rec["distance_mm"]) - truth[t]) / truth[t]
                    for t in codes
                    if t in truth and isinstance(rec.get("distance_mm"), (int, float))
                },
                "path": str((rec.get("live") or {}).get("path", "scan")),
            }
        )
    n_codes = max((len(t["codes"]) for t in truths), default=0)
    both = [r for r in rows if len(r["decoded"]) == n_codes]
    measured = [r for r in rows if len(r["own_pct"]) == n_codes]
    first = min(measured, key=lambda r: r["recv_after_t0_s"], default=None)
    entry_s = next((t["t_s"] for t in truths if len(t["codes"]) >= 2), math.nan)
    after = [r for r in rows if first is not None and r["recv_after_t0_s"] >= first["recv_after_t0_s"]]
    own_err = [abs(e) for r in measured for e in r["own_pct"].values()]
    # what the frame's one distance gives each decoded code, over every in-view result
    one_err = [abs(e) for r in rows for e in r["frame_pct"].values()]
    return {
        "results_in_view": len(rows),
        "every_code_decoded_pct": 100.0 * len(both) / len(rows) if rows else math.nan,
        "every_code_own_distance_pct": 100.0 * len(measured) / len(rows) if rows else math.nan,
        # after the per-code distances first arrived: how many results keep them
        "own_distance_kept_pct": 100.0 * sum(len(r["own_pct"]) == n_codes for r in after) / len(after)
        if after
        else math.nan,
        "entry_to_first_result_ms": 1e3
        * (min((r["recv_after_t0_s"] for r in rows), default=math.nan) - entry_s),
        "entry_to_own_distances_ms": math.nan
        if first is None
        else 1e3 * (first["recv_after_t0_s"] - entry_s),
        "own_distance_error_pct": {
            "mean_abs": float(np.mean(own_err)) if own_err else math.nan,
            "max_abs": float(np.max(own_err)) if own_err else math.nan,
        },
        "frame_distance_error_pct_per_code": {
            "mean_abs": float(np.mean(one_err)) if one_err else math.nan,
            "max_abs": float(np.max(one_err)) if one_err else math.nan,
        },
        "paths_measured": sorted({r["path"] for r in measured}),
    }


def run_two_codes(seed: int, cache_dir: Path) -> dict[str, Any]:
    """The two-code recording replayed in real time through the service, as the others."""
    path, info = make_two_code_recording(SEED_BASE + seed + 16_000, cache_dir)
    truths = [dict(f.truth or {}) for f in read_recording(path).frames]
    with tempfile.TemporaryDirectory(prefix="fzascan-live-") as tmp:
        cap, settings = replay(path, info["duration_s"], Path(tmp))
    out = analyse(cap, truths, TWO_CODES_FPS, info["duration_s"])
    if "error" not in out:
        with_capture = [
            (m, (rec.get("frame") or {}).get("captured_s"), (rec.get("truth") or {}).get("frame_index"))
            for m, rec in cap.messages
        ]
        t0 = min(
            c - truths[i]["t_s"]
            for _, c, i in with_capture
            if isinstance(c, (int, float)) and isinstance(i, int) and 0 <= i < len(truths)
        )
        out["per_code"] = per_code_figures(cap, truths, t0)
    return {"recording": {**info, "path": str(path)}, "service": settings, **out}


def two_codes_lines(r: dict[str, Any]) -> list[str]:
    """The two-code recording's table."""
    if "error" in r:
        return [f"two-codes: {r['error']}"]
    p = r["per_code"]
    near, far = TWO_CODES_MM
    lat = r["latency_ms"]
    return [
        f"Two {TWO_CODES_SIDE_MM:.0f} mm codes side by side at {near:.0f} and {far:.0f} mm "
        f"(paper-sim 512 x 512, 25 dB, 12-bit; blank {TWO_CODES_SCRIPT_S[0]} s, both codes "
        f"{TWO_CODES_SCRIPT_S[1]} s, blank {TWO_CODES_SCRIPT_S[2]} s at 30 fps), replayed live:",
        "",
        "| measure | value |",
        "|---|---|",
        f"| codes entering the view to their first result at the client | {_f(p['entry_to_first_result_ms'], unit=' ms')} |",
        f"| ... to the first result with every code's own distance | {_f(p['entry_to_own_distances_ms'], unit=' ms')} |",
        f"| results per second while the codes are in view | {_f(r['results_per_s_in_view'], '.1f')} |",
        f"| in-view results with every code decoded / with every code's own distance | "
        f"{_f(p['every_code_decoded_pct'], '.0f', ' %')} / {_f(p['every_code_own_distance_pct'], '.0f', ' %')} |",
        f"| results keeping every code's own distance once it arrived | {_f(p['own_distance_kept_pct'], '.0f', ' %')} |",
        f"| per-code distance error, own distance, mean / max | "
        f"{_f(p['own_distance_error_pct']['mean_abs'], '.2f')} / {_f(p['own_distance_error_pct']['max_abs'], '.2f', ' %')} |",
        f"| per-code error had each code taken the frame's distance (every result), mean / max | "
        f"{_f(p['frame_distance_error_pct_per_code']['mean_abs'], '.1f')} / "
        f"{_f(p['frame_distance_error_pct_per_code']['max_abs'], '.1f', ' %')} |",
        f"| capture-to-client latency p50 / p95 | {_f(lat['p50'])} / {_f(lat['p95'], unit=' ms')} |",
        f"| codes missed / decoded wrong | {r['codes_missed']} / {r['decoded_wrong']} |",
        "| results by path | " + ", ".join(f"{k} {v['results']}" for k, v in r["paths"].items()) + " |",
        "",
        f"- load average {r['loadavg_start_end'][0]:.1f} -> {r['loadavg_start_end'][1]:.1f}; {r['end_reason']}",
    ]


# -- the protocol ----------------------------------------------------------------------------
def run_recording(spec: RecordingSpec, seed: int, cache_dir: Path) -> dict[str, Any]:
    path, info = make_recording(spec, seed, cache_dir)
    truths = [dict(f.truth or {}) for f in read_recording(path).frames]
    with tempfile.TemporaryDirectory(prefix="fzascan-live-") as tmp:
        t = time.perf_counter()
        cap, settings = replay(path, info["duration_s"], Path(tmp))
        replay_s = time.perf_counter() - t
    out = analyse(cap, truths, spec.fps, info["duration_s"])
    return {"recording": {**info, "path": str(path)}, "service": settings, "replay_s": replay_s, **out}


@dataclasses.dataclass(frozen=True)
class LiveSize:
    """How often the paper-sim recording is replayed (each with a seed of its own; the DFM
    recording, 2.8 GB, once), whether the recordings follow the quick script, and the fresh
    frames of the cold-scan figure."""

    paper_sim_repeats: int
    cold_frames: int = 20
    quick_script: bool = False

    def repeats(self, name: str) -> int:
        return self.paper_sim_repeats if name == "paper-sim" else 1

    @property
    def frames(self) -> int:
        per_recording = {name: len(plan(spec)) for name, spec in specs(self.quick_script).items()}
        return sum(n * self.repeats(name) for name, n in per_recording.items()) + self.cold_frames


def run(
    quick: bool,
    seed: int,
    cache_dir: Path | None = None,
    recordings: Sequence[str] | None = None,
    cold_frames: int | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Every recording replayed (quick: paper-sim and dfm once; full: paper-sim with three
    seeds) and the cold scans; ``progress.update()`` after each step, if given."""
    size = PROTOCOLS[0].size(quick)
    cache_dir = cache_dir or Path("bench-out/live/recordings")
    chosen = specs(size.quick_script)
    names = list(recordings or chosen)
    out: dict[str, Any] = {"seed": SEED_BASE + seed, "quick": quick, "recordings": {}}
    # where the protocol's wall time goes (seconds): each step, in the order run
    steps: dict[str, float] = {}
    t = time.perf_counter()
    out["cold_scan"] = cold_scans(cold_frames or size.cold_frames, SEED_BASE + seed + 500)
    steps["cold scans"] = time.perf_counter() - t
    if progress is not None:
        progress.update()
    for name in names:
        for k in range(size.repeats(name)):
            label = name if k == 0 else f"{name}#{k + 1}"
            t_rec = time.perf_counter()
            rec_out = run_recording(chosen[name], SEED_BASE + seed + 1000 * k, cache_dir)
            out["recordings"][label] = rec_out
            made = rec_out["recording"]
            if not made.get("cached"):
                steps[f"{label}: making the recording"] = made["generate_s"]
            steps[f"{label}: replay (server start to last result)"] = rec_out.get("replay_s", math.nan)
            steps[f"{label}: the rest (reading, analysis)"] = (
                time.perf_counter() - t_rec - (0.0 if made.get("cached") else made["generate_s"])
            ) - rec_out.get("replay_s", 0.0)
            if progress is not None:
                progress.update()
        if name == "dfm":
            t_cold = time.perf_counter()
            rec = out["recordings"]["dfm"]["recording"]
            truths = [dict(f.truth or {}) for f in read_recording(rec["path"]).frames]
            out["cold_scan_dfm"] = cold_scans_recording(Path(rec["path"]), truths)
            steps["dfm: cold scans"] = time.perf_counter() - t_cold
    out["wall_s"] = time.perf_counter() - t
    out["steps_s"] = steps
    return out


def run_protocol(ctx: Context, size: LiveSize) -> dict[str, Any]:
    """The registry's entry: in this process, in real time (never on the batch engine)."""
    steps = 1 + sum(size.repeats(name) for name in specs(size.quick_script))
    progress = ctx.progress(steps, "step")
    try:
        return run(ctx.quick, ctx.seed, ctx.out / "recordings", None, size.cold_frames, progress)
    finally:
        progress.close()


def report(results: dict[str, Any]) -> list[str]:
    return ["## Live scanning, end to end (bench.live)", "", *report_lines(results)]


def _f(v: Any, fmt: str = ".0f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:{fmt}}{unit}"


def _stages_text(stages: dict[str, float]) -> str:
    names = {"focus": "focus", "admm": "ADMM", "decode": "decode", "refine": "distance fit"}
    parts = [f"{names.get(k, k)} {v:.0f}" for k, v in stages.items() if k != "total" and v >= 1.0]
    return ", ".join(parts)


def table_lines(results: dict[str, Any]) -> list[str]:
    lines = ["| measure | value | target |", "|---|---|---|"]
    for label, r in results["recordings"].items():
        if "error" in r:
            lines.append(f"| {label} | {r['error']} | |")
            continue
        dfm = label.startswith("dfm")
        shape = "x".join(str(s) for s in reversed(r["recording"]["shape"]))
        head = f"**{label}** ({shape}, {r['recording']['frames']} frames at 30 fps)"
        each = ", ".join(
            f"{e['label']} {_f(e['time_to_first_result_ms'])}"
            + (" (client late)" if e["client_connected_late"] else "")
            for e in r["entries"]
        )
        t_entry = TARGETS["dfm_entry_to_result_ms" if dfm else "entry_to_result_ms"]
        t_rate = TARGETS["dfm_results_per_s" if dfm else "results_per_s"]
        lat = r["latency_ms"]
        mark = "" if r["latency_source"] == "frame.captured_s" else " *"
        d = r["distance_error_pct"]
        lines += [
            f"| {head}: code entering the view to its first result at the client, median (each) | "
            f"{_f(r['entry_to_first_result_ms_median'], unit=' ms')} ({each}){mark} | <= {t_entry:.0f} ms |",
            f"| {label}: results per second while a code is in view (of which decoded it) | "
            f"{_f(r['results_per_s_in_view'], '.1f')} ({_f(r['decoded_per_s_in_view'], '.1f')}) | >= {t_rate:.0f} |",
            f"| {label}: capture-to-client latency p50 / p95 | {_f(lat['p50'])} / {_f(lat['p95'], unit=' ms')}{mark} | "
            f"<= {TARGETS['latency_p50_ms']:.0f} ms (p50) |",
            f"| {label}: frames of the 30 fps stream scanned (dropped) | {_f(r['frames_scanned_pct'], '.0f', ' %')} "
            f"({r['frames_dropped']} of {r['frames_delivered']}) | as many as the targets need |",
            f"| {label}: distance error of decoded results, mean abs / signed median / max | "
            f"{_f(d['mean_abs'], '.2f')} / {_f(d['median_signed'], '+.2f')} / {_f(d['max_abs'], '.2f', ' %')} "
            f"({d['decoded_results']} results) | as bench.core |",
            f"| {label}: codes missed / decoded wrong (scan errors) | {r['codes_missed']} / {r['decoded_wrong']} "
            f"({r['scan_errors']}) | 0 / 0 (0) |",
            f"| {label}: server CPU (whole machine busy) | {_f(r['server_cpu_cores'], '.2f')} cores "
            f"({_f(r['machine_cpu_cores_busy'], '.2f')} of {os.cpu_count()}) | both cores |",
            f"| {label}: scan time per result, median (by path: median x results) | "
            f"{_f(r['scan_ms_median'].get('total'), unit=' ms')} ("
            + ", ".join(f"{p} {_f(v['scan_ms_median'])} x {v['results']}" for p, v in r["paths"].items())
            + ") | |",
        ]
    c = results.get("cold_scan")
    if c:
        lines.append(
            f"| `fzascan scan` of one 512 x 512 frame, no hint (median over {c['frames']} frames) | "
            f"{c['total_ms_median']:.0f} ms ({_stages_text(c['stages_ms_median'])}; recognition "
            f"{c['recognition_pct']:.0f} %) | <= {TARGETS['cold_scan_ms']:.0f} ms |"
        )
    c = results.get("cold_scan_dfm")
    if c:
        lines.append(
            f"| full DFM frame (3072 x 2048), no hint (median over {c['frames']} frames of the recording) | "
            f"{c['total_ms_median']:.0f} ms ({_stages_text(c['stages_ms_median'])}) | |"
        )
    return lines


def script_text(segments: Sequence[dict[str, Any]]) -> str:
    """``blank 1 s, A 200 mm 1.5 s, A 200 -> 300 mm 1.5 s, ...`` from a recording's segments."""
    parts = []
    for seg in segments:
        if seg.get("code") is None:
            parts.append(f"blank {seg['duration_s']:g} s")
        elif seg.get("z_end_mm") not in (None, seg["z_start_mm"]):
            parts.append(
                f"{seg['code']} {seg['z_start_mm']:g} -> {seg['z_end_mm']:g} mm {seg['duration_s']:g} s"
            )
        else:
            parts.append(f"{seg['code']} {seg['z_start_mm']:g} mm {seg['duration_s']:g} s")
    return ", ".join(parts)


def report_lines(results: dict[str, Any]) -> list[str]:
    recorded = [
        r["recording"]["spec"]["segments"] for r in results["recordings"].values() if "recording" in r
    ]
    script = script_text(recorded[0] if recorded else [dataclasses.asdict(s) for s in SCRIPT])
    lines = [
        "Scripted recordings replayed in real time through `fzascan serve --driver replay --no-web` "
        f"(live mode, no loop, default settings) to a websocket client; {script}; 25 dB, 12-bit.",
        "",
        *table_lines(results),
    ]
    notes = []
    for label, r in results["recordings"].items():
        if "error" in r:
            continue
        lead = r["client_connected_after_first_capture_s"]
        if r.get("scan_errors"):
            notes.append(
                f"{label}: the service reported {r['scan_errors']} scan errors, the last: {r['last_error']}"
            )
        if r["latency_source"] != "frame.captured_s":
            notes.append(f"{label}: * results carry no `frame.captured_s`: {r['clock']}")
        notes.append(
            f"{label}: load average {r['loadavg_start_end'][0]:.1f} -> {r['loadavg_start_end'][1]:.1f}; "
            f"server start to first capture {r['server_start_to_first_capture_s']:.1f} s; client connected "
            f"{abs(lead):.2f} s {'after' if lead > 0 else 'before'} the first capture; "
            f"statuses seen {', '.join(r['statuses_seen'])}; {r['end_reason']}"
        )
    if notes:
        lines += ["", *[f"- {n}" for n in notes]]
    steps = results.get("steps_s")
    if steps:
        lines += [
            "",
            f"Wall time {results['wall_s']:.0f} s: "
            + "; ".join(f"{k} {v:.1f} s" for k, v in steps.items())
            + ".",
        ]
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="fzascan.bench.live", description="camera-rate live scanning, end to end"
    )
    parser.add_argument("--quick", action="store_true", help="each recording once (about a minute)")
    parser.add_argument("--out", type=Path, default=Path("bench-out/live"))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--recording", choices=tuple(SPECS), action="append", help="only these (repeatable)")
    parser.add_argument(
        "--cold-frames", type=int, help="fresh frames for the cold scan figure (default: 8 quick, 20 full)"
    )
    parser.add_argument(
        "--two-codes", action="store_true", help="only the two-code recording (codes at 180 and 300 mm)"
    )
    args = parser.parse_args(argv)
    if args.two_codes:
        return main_two_codes(args.seed, args.out)
    results: dict[str, Any] = {"machine": machine()}
    results["live"] = run(args.quick, args.seed, args.out / "recordings", args.recording, args.cold_frames)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    text = "\n".join(["# fzascan live benchmark", "", *report_lines(results["live"])]) + "\n"
    (args.out / "report.md").write_text(text)
    print(text)
    print(f"wrote {args.out}/results.json, report.md")
    return 0


def main_two_codes(seed: int, out: Path) -> int:
    results: dict[str, Any] = {"machine": machine(), "two_codes": run_two_codes(seed, out / "recordings")}
    out.mkdir(parents=True, exist_ok=True)
    (out / "two_codes.json").write_text(json.dumps(results, indent=1, default=float))
    text = (
        "\n".join(["# fzascan live benchmark: two codes", "", *two_codes_lines(results["two_codes"])]) + "\n"
    )
    (out / "two_codes.md").write_text(text)
    print(text)
    print(f"wrote {out}/two_codes.json, two_codes.md")
    return 0


PROTOCOLS = (
    Protocol(
        "live",
        "scripted recordings replayed in real time through fzascan serve to a websocket client",
        run_protocol,
        report,
        # quick: each recording once on the quick script; the cold-scan median over 8 fresh
        # frames (each QR version, 150-350 mm) instead of 20
        quick=LiveSize(paper_sim_repeats=1, cold_frames=8, quick_script=True),
        full=LiveSize(paper_sim_repeats=3),
        engine=False,
    ),
)


if __name__ == "__main__":
    raise SystemExit(main())
