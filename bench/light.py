"""Real light: recognition and distance error under a mains lamp's rolling-shutter bands,
and the exposure loop through the running service under a light that steps.

    fzascan bench [--quick] --protocol light [--protocol light-step]
    python -m fzascan.bench.light [--quick] [--protocol light|light-step]   (default: both)

Frames of this protocol's own seeds (``--seed``), every frame through
:func:`pipeline.scan.scan` with default options (the flicker estimate on, nothing known of
the mains or the line time):

flicker   512 x 512 ``paper-sim`` frames (QR v1-6, ECC L/M/Q/H in turn, 200 mm codes at
          150-350 mm, 25 dB against the fringe signal, 12-bit) under the simulator's
          ``flicker`` effect, one row per depth x period: the fundamental's depth, its
          period in rows, a random phase and a second harmonic at 30 % of it with a random
          phase of its own; the ``none`` row is the same frames without flicker
dfm       the full 3072 x 2048 DFM 37UX178 sensor, 18 cm codes, the same lamp at periods of
          the camera's rows (a 100 Hz flicker at its line times), scanned with automatic
          binning

Each row gives recognition, the mean and largest distance error, the flicker estimate's
found depth and period against the truth (mean relative error over the frames where one
was found), and how many frames it found none on. Prints a table and writes
``results.json`` (the suite's report takes the section as it is).

light-step (its own protocol: real time, in this process, never on the engine) runs
``fzascan serve --driver sim`` on 127.0.0.1 (a temporary journal, ``FZASCAN_EXPOSURE=auto``,
every other setting at its default) on a 512 x 512 ``paper-sim`` scene of one QR v2 of
200 mm at 250 mm at the scene's 30 fps, whose ``light_schedule`` holds 1, 20, 1, 0.05, 1
(relative to the nominal light) a segment each (quick 2.5 s, full 6 s). This process reads
every result from ``/ws/results`` and ``/health`` every :data:`HEALTH_POLL_S` (the exposure
loop's metering of the last frame: level, clipped share, exposure, gain; its frame count
places it on the stream). Times are on the stream's clock (the sim's ``stream_time_s``; its
zero the earliest ``frame.captured_s - stream_time_s``). Per segment: from the step's frame
at the camera to the first decoded result at the client, the decoded share of the results
of the last :data:`TAIL_S`, the share of metered frames with a clipped shadow after the
first :data:`SETTLE_S`, when the metered level first sat in the loop's band, and the
exposure and gain it kept; the run's results per second, paths, latency, frames dropped,
how far the camera fell behind its grid, and the server's CPU. Its plot,
``light_step_timeline.png``, shows every result and metered frame against stream time.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TypeGuard

import httpx
import numpy as np
import websockets

from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, qr_scene, render
from fzascan.service.exposure import ExposureConfig

from . import harness
from .common import ECC, NOISE, percent
from .live_client import Capture, machine_busy_s, process_cpu_s
from .registry import Context, Protocol

#: Relative amplitude of the lamp's second harmonic, as in the acceptance frames.
SECOND_HARMONIC = 0.3
#: Recognition and mean distance error the flicker rows are held to.
TARGETS = {"recognition_pct": 95.0, "distance_error_mean_pct": 1.0}


def line_time_us(period_rows: float, mains_hz: float = 50.0) -> float:
    """The line time at which a lamp on ``mains_hz`` bands every ``period_rows`` rows."""
    return 1e6 / (2.0 * mains_hz * period_rows)


@dataclasses.dataclass(frozen=True)
class LightSize:
    """Per flicker row (depth x period, plus one without) ``frames`` paper-sim frames; per
    DFM period ``dfm_frames`` full-sensor frames."""

    depths: tuple[float, ...]
    periods_rows: tuple[int, ...]
    frames_per_row: int
    dfm_periods_rows: tuple[int, ...]
    dfm_frames: int
    dfm_depth: float = 0.2

    @property
    def frames(self) -> int:
        rows = 1 + len(self.depths) * len(self.periods_rows)
        return rows * self.frames_per_row + len(self.dfm_periods_rows) * self.dfm_frames


@dataclasses.dataclass(frozen=True)
class FlickerFrame:
    """One frame to render and scan (parameters, not pixels: it travels to the engine)."""

    row: str
    camera: str
    payload: str
    version: int
    ecc: str
    side_mm: float
    distance_mm: float
    seed: int
    depth: float
    period_rows: float
    phase_deg: float
    harmonic_phase_deg: float


def flicker_effect(f: FlickerFrame) -> dict[str, Any]:
    return {
        "name": "flicker",
        "depth": f.depth,
        "mains_hz": 50.0,
        "line_time_us": line_time_us(f.period_rows),
        "harmonics": [SECOND_HARMONIC],
        "harmonic_phases_deg": [f.harmonic_phase_deg],
        "phase_deg": f.phase_deg,
    }


def flicker_frame(f: FlickerFrame) -> dict[str, Any]:
    """Render, scan, and score one frame."""
    effects = [flicker_effect(f), *NOISE] if f.depth > 0 else list(NOISE)
    scene = qr_scene(
        f.payload,
        f.distance_mm,
        version=f.version,
        ecc=f.ecc,
        side_mm=f.side_mm,
        camera=f.camera,
        effects=effects,
        seed=f.seed,
    )
    pixels = render(scene)[0].astype(np.uint16)
    result = scan(pixels, PRESETS[f.camera], ScanOptions(keep_images=False))
    found = result.quality.flicker
    return {
        "row": f.row,
        "distance_mm": f.distance_mm,
        "version": f.version,
        "ok": f.payload in [c.text for c in result.codes],
        "error": abs(result.distance_mm - f.distance_mm) / f.distance_mm,
        "depth": f.depth,
        "period_rows": f.period_rows,
        "found_depth": None if found is None else found.depth,
        "found_period_rows": None if found is None else found.period_rows,
        "scan_ms": result.timings_ms["total"],
        "flicker_ms": result.timings_ms.get("flicker"),
    }


def _row_name(depth: float, period: float) -> str:
    return "none" if depth == 0 else f"depth {depth:.0%}, period {period:g} rows"


def plan(size: LightSize, seed: int) -> list[FlickerFrame]:
    """Every frame of a run: the same codes and distances in every paper-sim row (so the rows
    differ only by the lamp), each row's phases its own."""
    rng = np.random.default_rng([seed, 24])
    codes = []
    for i in range(size.frames_per_row):
        version, ecc = 1 + i % 6, ECC[(i // 6) % 4]
        codes.append((version, ecc, float(rng.integers(150, 351)), int(rng.integers(1 << 30))))
    cells = [(0.0, 0.0)] + [(d, float(p)) for d in size.depths for p in size.periods_rows]
    out = []
    for depth, period in cells:
        for i, (version, ecc, z, frame_seed) in enumerate(codes):
            out.append(
                FlickerFrame(
                    _row_name(depth, period),
                    "paper-sim",
                    f"L{version}{ecc}{int(z)}-{i:02d}",
                    version,
                    ecc,
                    200.0,
                    z,
                    frame_seed,
                    depth,
                    period,
                    float(rng.uniform(0, 360)),
                    float(rng.uniform(0, 360)),
                )
            )
    for period in size.dfm_periods_rows:
        for i in range(size.dfm_frames):
            version = 1 + (i * 5 + period) % 6
            z = float(rng.integers(150, 351))
            out.append(
                FlickerFrame(
                    f"dfm: depth {size.dfm_depth:.0%}, period {period} rows",
                    "dfm37ux178",
                    f"D{version}{int(z)}-{i:02d}",
                    version,
                    "M",
                    180.0,
                    z,
                    int(rng.integers(1 << 30)),
                    size.dfm_depth,
                    float(period),
                    float(rng.uniform(0, 360)),
                    float(rng.uniform(0, 360)),
                )
            )
    return out


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    err = [r["error"] for r in rows]
    found = [r for r in rows if r["found_depth"] is not None]
    out: dict[str, Any] = {
        "frames": len(rows),
        "recognition_pct": percent([r["ok"] for r in rows]),
        "distance_error_mean_pct": percent(err),
        "distance_error_max_pct": 100.0 * max(err),
        "flicker_found": len(found),
        "scan_ms_median": statistics.median(r["scan_ms"] for r in rows),
    }
    if found and rows[0]["depth"] > 0:
        out["depth_error_pct"] = percent([abs(r["found_depth"] / r["depth"] - 1) for r in found])
        out["period_error_pct"] = percent([abs(r["found_period_rows"] / r["period_rows"] - 1) for r in found])
    return out


def run_light(ctx: Context, size: LightSize) -> dict[str, Any]:
    frames = plan(size, ctx.seed)
    rows = ctx.map(flicker_frame, frames)
    by_row: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_row.setdefault(r["row"], []).append(r)
    return {
        "second_harmonic": SECOND_HARMONIC,
        "targets": TARGETS,
        "rows": {name: summarise(rs) for name, rs in by_row.items()},
        "frames": rows,
    }


def report_light(section: dict[str, Any]) -> list[str]:
    t = section["targets"]
    lines = [
        "## Light: a mains lamp's rolling-shutter bands (second harmonic at "
        f"{section['second_harmonic']:.0%}, random phases)",
        "",
        f"Target on every banded row: >= {t['recognition_pct']:.0f} % recognition, "
        f"<= {t['distance_error_mean_pct']:.0f} % mean distance error.",
        "",
        "| row | frames | recognition (%) | distance error mean / max (%) | flicker found | "
        "depth / period error (%) | scan median (ms) |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, r in section["rows"].items():
        est = f"{r['depth_error_pct']:.1f} / {r['period_error_pct']:.2f}" if "depth_error_pct" in r else "-"
        lines.append(
            f"| {name} | {r['frames']} | {r['recognition_pct']:.0f} | {r['distance_error_mean_pct']:.2f} / "
            f"{r['distance_error_max_pct']:.2f} | {r['flicker_found']} | {est} | {r['scan_ms_median']:.0f} |"
        )
    return lines


# -- light steps through the running service --------------------------------------------------

#: The scene's light, relative to its nominal one, segment by segment: x20 up, back, x0.05
#: down, back.
STEP_LEVELS: tuple[float, ...] = (1.0, 20.0, 1.0, 0.05, 1.0)
#: What each step is held to: the code read again at the client within ``read_after_step_s``
#: of the step; of the results of the last :data:`TAIL_S` of a segment at least
#: ``decoded_tail_pct`` decoded; after the segment's first :data:`SETTLE_S` under
#: ``clipped_frames_pct`` of the metered frames with any of the shadow clipped.
STEP_TARGETS = {"read_after_step_s": 0.5, "decoded_tail_pct": 95.0, "clipped_frames_pct": 2.0}
SETTLE_S = 0.5
TAIL_S = 2.0
#: How often ``/health`` is read while the stream runs. Each read shows the exposure loop's
#: metering of the last frame it saw, numbered by its frame count, so the clipped share of a
#: segment is that of the frames the reads landed on; each read also costs the server CPU
#: beside its scans, so not every frame is read: most of them at 30 fps.
HEALTH_POLL_S = 0.04
#: Seeds of this part's own, apart from the flicker rows'.
STEP_SEED_BASE = 24_100
#: The server's start (imports, every scan thread's warm-up) may take this long on a loaded
#: machine before the stream begins.
SERVER_START_TIMEOUT_S = 180.0
#: How long the client waits, once the camera has passed the schedule's end, for the scans in
#: flight to come back.
STREAM_END_WAIT_S = 15.0


@dataclasses.dataclass(frozen=True)
class LightStepSize:
    """One stream of ``len(levels)`` segments of ``segment_s`` each at ``fps``: one QR code
    (``version``, ``side_mm`` at ``distance_mm``) before ``camera`` (a preset name or a camera
    dict, as a scene names it) under a light that holds each level for a segment."""

    segment_s: float
    levels: tuple[float, ...] = STEP_LEVELS
    fps: float = 30.0
    camera: Any = "paper-sim"
    version: int = 2
    distance_mm: float = 250.0
    side_mm: float = 200.0

    @property
    def duration_s(self) -> float:
        return self.segment_s * len(self.levels)

    @property
    def frames(self) -> int:
        return round(self.duration_s * self.fps)

    def schedule(self) -> list[tuple[float, float]]:
        """The ``light_schedule``'s steps: (stream time, level) from each segment's start."""
        return [(k * self.segment_s, float(level)) for k, level in enumerate(self.levels)]


def step_payload(seed: int) -> str:
    return f"LIGHT-STEP-{seed}"


def step_scene(size: LightStepSize, seed: int) -> dict[str, Any]:
    """The scene JSON the sim driver streams: the code, the light's schedule, the scene's fps
    (the driver's rate). Checked here, so a bad size fails before a server starts."""
    scene = {
        "camera": size.camera,
        "objects": [
            {
                "kind": "qr",
                "payload": step_payload(seed),
                "version": size.version,
                "ecc": "M",
                "side_mm": size.side_mm,
                "distance_mm": size.distance_mm,
            }
        ],
        "effects": [{"name": "light_schedule", "levels": [[t, v] for t, v in size.schedule()]}],
        "seed": seed,
        "fps": size.fps,
    }
    Scene.from_dict(scene)
    return scene


def _number(v: Any) -> TypeGuard[float]:
    """A finite number (not a bool): a figure a record or ``/health`` may leave out."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


async def _step_client(
    port: int, proc: subprocess.Popen[bytes], size: LightStepSize
) -> tuple[Capture, list[dict[str, Any]]]:
    """Every result from ``/ws/results`` (from the journal's start) and ``/health`` every
    :data:`HEALTH_POLL_S` until a frame past the schedule's end has come back (or the server
    exits, the socket closes, or the time runs out): the capture and the exposure samples."""
    cap = Capture(loadavg_start=os.getloadavg())
    ws = await harness.connect_websocket(
        f"ws://{harness.LOOPBACK}:{port}/ws/results?after=0", proc=proc, timeout_s=SERVER_START_TIMEOUT_S
    )
    cap.connected_s = time.time()
    last_t = [-math.inf]

    async def receive() -> None:
        with contextlib.suppress(websockets.exceptions.ConnectionClosed):
            async for text in ws:
                rec = json.loads(text)
                cap.messages.append((time.time(), rec))
                t = (rec.get("truth") or {}).get("stream_time_s")
                if _number(t):
                    last_t[0] = max(last_t[0], float(t))

    samples: list[dict[str, Any]] = []
    client = httpx.Client(timeout=5.0)
    url = f"http://127.0.0.1:{port}/health"

    def poll() -> tuple[dict[str, Any] | None, float]:
        try:
            health: dict[str, Any] = client.get(url).json()
        except (httpx.HTTPError, ValueError):
            return None, time.time()
        return health, time.time()

    def cpu() -> tuple[float, float, float]:
        return time.time(), process_cpu_s(proc.pid), machine_busy_s()

    receiver = asyncio.create_task(receive())
    started: float | None = None  # monotonic time the stream was first seen running
    past_end: float | None = None  # monotonic time the loop was first seen past the schedule
    hard = time.monotonic() + SERVER_START_TIMEOUT_S + size.duration_s + 60.0
    try:
        while True:
            t_poll = time.monotonic()
            health, now = await asyncio.to_thread(poll)
            if health is not None:
                cap.health = health
                cap.statuses.setdefault(str(health.get("status")), now)
                exposure = health.get("exposure") or {}
                frames = exposure.get("frames")
                if isinstance(frames, int) and frames > 0:
                    if started is None:
                        started = t_poll
                        cap.samples.append(await asyncio.to_thread(cpu))
                    samples.append({"wall_s": now, **exposure})
                    if frames > size.frames and past_end is None:
                        past_end = t_poll
                        cap.samples.append(await asyncio.to_thread(cpu))
            if last_t[0] >= size.duration_s:
                cap.end_reason = "a frame past the schedule's end came back: every step's results are in"
                break
            if past_end is not None and t_poll - past_end > STREAM_END_WAIT_S:
                cap.end_reason = f"no result of a frame past the schedule's end within {STREAM_END_WAIT_S:g} s of its capture"
                break
            if proc.poll() is not None:
                cap.end_reason = f"server exited ({proc.returncode})"
                break
            if receiver.done():
                cap.end_reason = "websocket closed by the server"
                break
            if time.monotonic() > hard or (started is not None and t_poll - started > size.duration_s + 60):
                cap.end_reason = "timed out waiting for the stream to pass the schedule's end"
                break
            await asyncio.sleep(max(0.0, t_poll + HEALTH_POLL_S - time.monotonic()))
    finally:
        client.close()
        await ws.close()
        receiver.cancel()
        with contextlib.suppress(asyncio.CancelledError):
            await receiver
    cap.loadavg_end = os.getloadavg()
    return cap, samples


def serve_light_steps(
    size: LightStepSize, seed: int, work: Path, *, settings: dict[str, str] | None = None
) -> tuple[Capture, list[dict[str, Any]], dict[str, Any]]:
    """``fzascan serve --driver sim`` of :func:`step_scene` on 127.0.0.1 in a subprocess (a
    temporary journal, ``FZASCAN_EXPOSURE=auto``, every other setting at its default) while
    this process reads its websocket and ``/health`` (:func:`_step_client`): the capture, the
    exposure samples and how the server was run. ``settings``: more ``FZASCAN_...`` variables,
    to see what a setting changes (the protocol runs the defaults). The sim camera never ends
    its stream, so the client ends it once the schedule has passed (bench.live's replays end
    by themselves)."""
    scene_path = work / "scene.json"
    scene_path.write_text(json.dumps(step_scene(size, seed), indent=1))
    defaults = {k: v for k, v in os.environ.items() if not k.startswith("FZASCAN_")}  # defaults only
    env = harness.serve_env(work / "journal.sqlite3", defaults, FZASCAN_EXPOSURE="auto", **(settings or {}))
    log_path = work / "serve.log"
    with open(log_path, "wb") as log:
        spawned = time.time()
        server = harness.start(scene_path, env, "--no-web", driver="sim", log=log)
        cmd, port, proc = server.cmd, server.port, server.proc
        try:
            cap, samples = asyncio.run(_step_client(port, proc, size))
            cap.spawned_s = spawned
        except BaseException:
            tail = log_path.read_text(errors="replace")[-2000:]
            print(f"bench.light: the server's log ends:\n{tail}", file=sys.stderr)
            raise
        finally:
            harness.stop(proc)
    run_as: dict[str, Any] = {
        "command": " ".join(["fzascan", *cmd[3:]]).replace(str(scene_path), "scene.json"),
        "env": {k: v for k, v in env.items() if k.startswith("FZASCAN_") and k != "FZASCAN_JOURNAL_PATH"},
    }
    return cap, samples, run_as


def step_rows(
    cap: Capture, samples: Sequence[dict[str, Any]], *, payload: str, fps: float
) -> tuple[list[dict[str, Any]], list[dict[str, Any]], float | None]:
    """The results and the metered frames, in seconds after stream time zero (the wall time
    of the earliest ``frame.captured_s - stream_time_s``, also returned; None without a result
    that says its capture): each result's frame time ``t_s`` (the sim's ``stream_time_s``),
    when it was captured (``captured_at_s``) and reached the client (``recv_s``), whether it
    read ``payload``, its exposure, gain and light; each frame the ``/health`` reads landed on,
    once (the loop's frame count ``n`` is frame ``n - 1`` of the stream, at ``(n - 1) / fps``),
    with when ``/health`` first and last showed it (``read_s``, ``last_read_s``). A camera that falls behind its stream's grid (the sim
    delivers the frames it is late for at once) captures frame time ``t`` after ``t``."""
    results: list[dict[str, Any]] = []
    for received, rec in cap.messages:
        truth = rec.get("truth") or {}
        frame = rec.get("frame") or {}
        t = truth.get("stream_time_s")
        if not _number(t):
            continue
        timings = rec.get("timings_ms") or {}
        results.append(
            {
                "t_s": float(t),
                "recv_wall_s": received,
                "captured_s": frame.get("captured_s"),
                "decoded": payload in [c.get("text") for c in rec.get("codes", [])],
                "exposure_us": frame.get("exposure_us"),
                "gain_db": frame.get("gain_db"),
                "light_level": truth.get("light_level"),
                "path": str((rec.get("live") or {}).get("path", "scan")),
                "accumulated_frames": (rec.get("live") or {}).get("accumulated_frames"),
                "accumulation_reset": (rec.get("live") or {}).get("accumulation_reset"),
                "scan_ms": timings.get("total"),
            }
        )
    offsets = [r["captured_s"] - r["t_s"] for r in results if _number(r["captured_s"])]
    t0 = min(offsets) if offsets else None
    for r in results:
        recv_wall, captured = r.pop("recv_wall_s"), r.pop("captured_s")
        r["recv_s"] = None if t0 is None else recv_wall - t0
        r["captured_at_s"] = captured - t0 if t0 is not None and _number(captured) else None
        r["latency_ms"] = 1e3 * (recv_wall - captured) if _number(captured) else None
    metered: dict[int, dict[str, Any]] = {}
    for s in samples:
        n = s.get("frames")
        if not isinstance(n, int) or n < 1 or not _number(s.get("clipped_fraction")):
            continue
        if n in metered:
            metered[n]["last_read_s"] = None if t0 is None else s["wall_s"] - t0
            continue
        metered[n] = {
            "t_s": (n - 1) / fps,
            "level": s.get("level"),
            "clipped_fraction": float(s["clipped_fraction"]),
            "exposure_us": s.get("exposure_us"),
            "gain_db": s.get("gain_db"),
            "state": s.get("state"),
            "read_s": None if t0 is None else s["wall_s"] - t0,
            "last_read_s": None if t0 is None else s["wall_s"] - t0,
        }
    return results, [metered[n] for n in sorted(metered)], t0


def _median_of(rows: Sequence[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if _number(r.get(key))]
    return float(statistics.median(values)) if values else None


def segment_figures(
    results: Sequence[dict[str, Any]],
    metered: Sequence[dict[str, Any]],
    *,
    schedule: Sequence[tuple[float, float]],
    end_s: float,
    settle_s: float = SETTLE_S,
    tail_s: float = TAIL_S,
    target: float = ExposureConfig.target,
    dead_band: float = ExposureConfig.dead_band,
) -> list[dict[str, Any]]:
    """Each segment of ``schedule`` (to the next step, the last to ``end_s``) from the
    results (``t_s``: frame time; ``captured_at_s``, ``recv_s``: captured, at the client;
    ``decoded``) and the metered frames (``t_s``, ``last_read_s``: when ``/health`` last showed it,
    ``level``, ``clipped_fraction``), as :func:`step_rows` gives them:

    - ``step_captured_s``: when the step's first frame was captured, at the latest sign that it
      was not yet (the last capture or ``/health`` read of an earlier frame; the step's frame
      time if none is later): a camera behind its grid delivers the step late, and what a
      client waits for is the read after the light changed at the camera;
      ``capture_lag_s``: that, after the step's frame time;
    - ``read_after_step_s``: from there to the first decoded result of the segment's frames at
      the client; ``first_read_frame_after_step_s``: that result's frame time after the step;
    - ``decoded_tail_pct``: the decoded share of the results of the segment's last ``tail_s``;
    - ``clipped_frames_pct``: the share of the metered frames after its first ``settle_s``
      with any sample at the clip threshold (the loop's ``clipped_fraction`` above 0);
    - ``settled_after_s``: the first metered frame after the step in the loop's band around
      ``target`` and not clipped (a bound: the frames between reads are not seen).

    A figure without the rows it needs is None."""
    out: list[dict[str, Any]] = []
    low, high = target * (1 - dead_band), target * (1 + dead_band)
    for k, (start, level) in enumerate(schedule):
        end = schedule[k + 1][0] if k + 1 < len(schedule) else end_s
        seg = [r for r in results if start <= r["t_s"] < end]
        read = [r for r in seg if r["decoded"] and _number(r.get("recv_s"))]
        first = min(read, key=lambda r: r["recv_s"], default=None)
        tail = [r for r in seg if r["t_s"] >= end - tail_s]
        frames = [m for m in metered if start <= m["t_s"] < end]
        late = [m for m in frames if m["t_s"] >= start + settle_s]
        clipped = [m for m in late if m["clipped_fraction"] > 0]
        before = [r["captured_at_s"] for r in results if r["t_s"] < start and _number(r.get("captured_at_s"))]
        before += [m["last_read_s"] for m in metered if m["t_s"] < start and _number(m.get("last_read_s"))]
        step_at = max([start, *before])
        settled = next(
            (
                m
                for m in frames
                if _number(m.get("level")) and low <= m["level"] <= high and m["clipped_fraction"] == 0
            ),
            None,
        )
        out.append(
            {
                "segment": k,
                "start_s": start,
                "end_s": end,
                "level": level,
                "step": None if k == 0 else level / schedule[k - 1][1],
                "results": len(seg),
                "decoded": sum(r["decoded"] for r in seg),
                "step_captured_s": step_at,
                "capture_lag_s": step_at - start,
                "read_after_step_s": None if first is None else first["recv_s"] - step_at,
                "first_read_frame_after_step_s": None if first is None else first["t_s"] - start,
                "tail_results": len(tail),
                "decoded_tail_pct": percent([r["decoded"] for r in tail]) if tail else None,
                "metered_frames": len(late),
                "clipped_frames": len(clipped),
                "clipped_frames_pct": percent([m["clipped_fraction"] > 0 for m in late]) if late else None,
                "clipped_fraction_max": max((m["clipped_fraction"] for m in late), default=None),
                "settled_after_s": None if settled is None else settled["t_s"] - start,
                "exposure_us_tail": _median_of(tail, "exposure_us"),
                "gain_db_tail": _median_of(tail, "gain_db"),
            }
        )
    return out


def meets_targets(segment: dict[str, Any], targets: dict[str, float] = STEP_TARGETS) -> dict[str, bool]:
    """Which targets a segment meets (the read after a step only where there is a step)."""
    out = {}
    if segment["step"] is not None:
        v = segment["read_after_step_s"]
        out["read_after_step_s"] = v is not None and v <= targets["read_after_step_s"]
    v = segment["decoded_tail_pct"]
    out["decoded_tail_pct"] = v is not None and v >= targets["decoded_tail_pct"]
    v = segment["clipped_frames_pct"]
    out["clipped_frames_pct"] = v is not None and v < targets["clipped_frames_pct"]
    return out


def run_light_step(ctx: Context, size: LightStepSize) -> dict[str, Any]:
    """The registry's entry: the stream through the real service, in this process's time."""
    seed = STEP_SEED_BASE + ctx.seed
    progress = ctx.progress(1, "stream")
    try:
        return light_step(size, seed)
    finally:
        progress.update()
        progress.close()


def light_step(size: LightStepSize, seed: int, *, settings: dict[str, str] | None = None) -> dict[str, Any]:
    """One stream of ``size`` through ``fzascan serve`` (``settings``: as
    :func:`serve_light_steps`): its section (:func:`step_section`)."""
    t = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="fzascan-light-step-") as tmp:
        cap, samples, service = serve_light_steps(size, seed, Path(tmp), settings=settings)
    return step_section(
        size, seed=seed, cap=cap, samples=samples, service=service, wall_s=time.perf_counter() - t
    )


def step_section(
    size: LightStepSize,
    *,
    seed: int,
    cap: Capture,
    samples: Sequence[dict[str, Any]],
    service: dict[str, Any],
    wall_s: float,
) -> dict[str, Any]:
    """What one stream gave (its capture and ``/health``'s exposure samples): the results, the
    metered frames, each segment's figures with the targets they meet, and how the run went."""
    results, metered, t0 = step_rows(cap, samples, payload=step_payload(seed), fps=size.fps)
    in_schedule = [r for r in results if r["t_s"] < size.duration_s]
    segments = segment_figures(results, metered, schedule=size.schedule(), end_s=size.duration_s)
    for s in segments:
        s["meets"] = meets_targets(s)
    h = cap.health or {}
    worker = h.get("worker", {})
    cpu: dict[str, float | None] = {"server_cpu_cores": None, "machine_cpu_cores_busy": None}
    if len(cap.samples) >= 2 and cap.samples[-1][0] > cap.samples[0][0]:
        (w0, s0, m0), (w1, s1, m1) = cap.samples[0], cap.samples[-1]
        cpu = {"server_cpu_cores": (s1 - s0) / (w1 - w0), "machine_cpu_cores_busy": (m1 - m0) / (w1 - w0)}
    return {
        "size": dataclasses.asdict(size),
        "seed": seed,
        "targets": STEP_TARGETS,
        "settle_s": SETTLE_S,
        "tail_s": TAIL_S,
        "service": service,
        "segments": segments,
        "results": results,
        "metered": metered,
        "results_in_schedule": len(in_schedule),
        "results_per_s": len(in_schedule) / size.duration_s,
        "frames_in_schedule": size.frames,
        "metered_in_schedule": sum(m["t_s"] < size.duration_s for m in metered),
        "health_reads": len(samples),
        "latency_ms_p50": _median_of(in_schedule, "latency_ms"),
        "scan_ms_p50": _median_of(in_schedule, "scan_ms"),
        "paths": {
            p: sum(r["path"] == p for r in in_schedule) for p in sorted({r["path"] for r in in_schedule})
        },
        "frames_captured": worker.get("frames_captured"),
        "frames_dropped": worker.get("frames_dropped"),
        "scan_errors": worker.get("scan_errors"),
        "exposure_final": h.get("exposure"),
        "server_start_to_stream_s": None if t0 is None else t0 - cap.spawned_s,
        # over the stream, from its first frame metered to the first past the schedule
        **cpu,
        "cpus": os.cpu_count(),
        "loadavg_start_end": [cap.loadavg_start[0], cap.loadavg_end[0]],
        "end_reason": cap.end_reason,
        "wall_s": wall_s,
    }


def _fmt(v: Any, spec: str = ".2f") -> str:
    return "-" if v is None else f"{v:{spec}}"


def report_light_step(section: dict[str, Any]) -> list[str]:
    t, size = section["targets"], section["size"]
    shape = "paper-sim" if size["camera"] == "paper-sim" else "its camera"
    lines = [
        "## Light steps through the running service",
        "",
        f"`fzascan serve --driver sim` ({shape}, one QR v{size['version']} of {size['side_mm']:g} mm at "
        f"{size['distance_mm']:g} mm, {size['fps']:g} fps, `FZASCAN_EXPOSURE=auto`) under a light of "
        + " -> ".join(f"{v:g}" for v in size["levels"])
        + f", {size['segment_s']:g} s each; every result from the websocket, `/health` read every "
        f"{HEALTH_POLL_S * 1e3:.0f} ms for the exposure loop's metering. Targets: the code read again "
        f"within {t['read_after_step_s']:g} s of each step, >= {t['decoded_tail_pct']:g} % of the results "
        f"of a segment's last {section['tail_s']:g} s decoded, under {t['clipped_frames_pct']:g} % of the "
        f"frames with clipped shadow after its first {section['settle_s']:g} s.",
        "",
        "| segment | light | step to the first read at the client (s) (its frame after the step; the "
        "camera behind its grid by) | decoded in the last "
        f"{section['tail_s']:g} s (%) | frames clipped after {section['settle_s']:g} s (%) (of metered) | "
        "in band after (s) | exposure (us) / gain (dB), last 2 s |",
        "|---|---|---|---|---|---|---|",
    ]
    for s in section["segments"]:
        ok = s["meets"]

        def mark(key: str, ok: dict[str, bool] = ok) -> str:
            return "" if ok.get(key, True) else " **(missed)**"

        step = "start" if s["step"] is None else f"x{s['step']:g}"
        lines.append(
            f"| {s['start_s']:g}-{s['end_s']:g} s ({step}) | {s['level']:g} | "
            f"{_fmt(s['read_after_step_s'])} ({_fmt(s['first_read_frame_after_step_s'])}; "
            f"{_fmt(s['capture_lag_s'])}){mark('read_after_step_s')} | "
            f"{_fmt(s['decoded_tail_pct'], '.0f')} of {s['tail_results']}{mark('decoded_tail_pct')} | "
            f"{_fmt(s['clipped_frames_pct'], '.1f')} ({s['clipped_frames']} of {s['metered_frames']})"
            f"{mark('clipped_frames_pct')} | {_fmt(s['settled_after_s'])} | "
            f"{_fmt(s['exposure_us_tail'], '.0f')} / {_fmt(s['gain_db_tail'], '.1f')} |"
        )
    lines += [
        "",
        f"- {section['results_in_schedule']} results over the {section['frames_in_schedule']} frames "
        f"({section['results_per_s']:.1f} per s; by path "
        + ", ".join(f"{k} {v}" for k, v in section["paths"].items())
        + f"), {section['metered_in_schedule']} of the frames metered through `/health`; "
        f"capture-to-client latency p50 {_fmt(section['latency_ms_p50'], '.0f')} ms, scan p50 "
        f"{_fmt(section['scan_ms_p50'], '.0f')} ms; frames dropped {section['frames_dropped']} of "
        f"{section['frames_captured']} captured; the camera behind its grid by "
        f"{_fmt(section['segments'][-1]['capture_lag_s'], '.1f')} s at the last step; server CPU "
        f"{_fmt(section['server_cpu_cores'])} cores, the machine's busy {_fmt(section['machine_cpu_cores_busy'])} "
        f"of {section['cpus']}; server start to the stream "
        f"{_fmt(section['server_start_to_stream_s'], '.1f')} s; load average "
        f"{section['loadavg_start_end'][0]:.1f} -> {section['loadavg_start_end'][1]:.1f}; {section['end_reason']}",
    ]
    return lines


def plot_light_step(section: dict[str, Any], out: Path) -> list[str]:
    """``light_step_timeline.png``: per result its exposure, gain, light and whether it read the
    code; per metered frame its level and clipped share; against stream time, steps marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results, metered = section["results"], section["metered"]
    end = section["size"]["segment_s"] * len(section["size"]["levels"])
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), dpi=110, sharex=True)
    ax_e, ax_m, ax_l, ax_d = axes

    def xs(rows: Sequence[dict[str, Any]], key: str) -> tuple[list[float], list[float]]:
        kept = [r for r in rows if _number(r.get(key)) and r["t_s"] <= end]
        return [r["t_s"] for r in kept], [float(r[key]) for r in kept]

    ax_e.plot(*xs(results, "exposure_us"), ".-", color="tab:blue", ms=3, lw=0.8, label="exposure (us)")
    ax_e.set_yscale("log")
    ax_e.set_ylabel("exposure (us)")
    ax_g = ax_e.twinx()
    ax_g.plot(*xs(results, "gain_db"), ".-", color="tab:orange", ms=3, lw=0.8, label="gain (dB)")
    ax_g.set_ylabel("gain (dB)")
    ax_m.plot(*xs(metered, "level"), ".", color="tab:green", ms=3, label="level (99.9th pct / full scale)")
    ax_m.plot(*xs(metered, "clipped_fraction"), "x", color="tab:red", ms=4, label="clipped share")
    ax_m.set_ylabel("metered")
    ax_m.legend(loc="upper right", fontsize=7)
    times, levels = xs(results, "light_level")
    ax_l.step(
        [s["start_s"] for s in section["segments"]] + [end],
        [s["level"] for s in section["segments"]] + [section["segments"][-1]["level"]],
        where="post",
        color="0.6",
        lw=1,
    )
    ax_l.plot(times, levels, ".", color="tab:purple", ms=3)
    ax_l.set_yscale("log")
    ax_l.set_ylabel("light level")
    read = [r for r in results if r["t_s"] <= end]
    ax_d.plot(
        [r["t_s"] for r in read if r["decoded"]],
        [1] * sum(r["decoded"] for r in read),
        "|",
        color="tab:green",
        ms=10,
        label="decoded",
    )
    ax_d.plot(
        [r["t_s"] for r in read if not r["decoded"]],
        [0] * sum(not r["decoded"] for r in read),
        "|",
        color="tab:red",
        ms=10,
        label="not decoded",
    )
    ax_d.set_yticks([0, 1], ["no", "yes"])
    ax_d.set_ylim(-0.5, 1.5)
    ax_d.set_ylabel("decoded")
    ax_d.set_xlabel("stream time (s), the frame's")
    for ax in axes:
        for s in section["segments"][1:]:
            ax.axvline(s["start_s"], color="k", lw=0.8, ls="--", alpha=0.6)
        ax.grid(alpha=0.3)
    ax_e.set_title(f"light steps through the service: {len(read)} results, dashed: the steps")
    fig.tight_layout()
    fig.savefig(out / "light_step_timeline.png")
    plt.close(fig)
    return ["light_step_timeline.png"]


PROTOCOLS = (
    Protocol(
        "light",
        "a mains lamp's rolling-shutter bands: recognition and distance error by depth x period, and the DFM",
        run_light,
        report_light,
        # quick: the corners of the acceptance range, two frames a row, one DFM frame
        quick=LightSize((0.1, 0.3), (60, 400), 2, (1000,), 1),
        full=LightSize((0.1, 0.2, 0.3), (60, 120, 180, 260, 400), 24, (150, 600, 1300), 8),
    ),
    Protocol(
        "light-step",
        "the light stepping x20 up, x0.05 down and back: reads, decoded share and clipping through the service",
        run_light_step,
        report_light_step,
        # quick: every step, 2.5 s a segment (the last 2 s of each after the 0.5 s to settle)
        quick=LightStepSize(2.5),
        full=LightStepSize(6.0),
        plot=plot_light_step,
        engine=False,
    ),
)


if __name__ == "__main__":
    from fzascan.bench.run import main

    args = sys.argv[1:]
    if "--protocol" not in args:
        args = ["--protocol", "light", "--protocol", "light-step", *args]
    raise SystemExit(main(["--out", "bench-out/light", *args]))
