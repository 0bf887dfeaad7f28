"""Camera-rate live scanning as a user sees it: the live benchmark's protocol.

    .venv/bin/python -m fzascan.bench.live [--quick] [--out DIR] [--seed N] [--recording NAME ...]
    .venv/bin/python -m fzascan.bench.live --two-codes [--out DIR] [--seed N]
    .venv/bin/fzascan bench --quick --protocol live

Scripted recordings of the scene simulator are replayed in real time through the real
service, ``fzascan serve --driver replay --no-web`` in a subprocess on 127.0.0.1 (live mode:
the newest frame wins, not ``FZASCAN_REPLAY_LOSSLESS``; ``FZASCAN_REPLAY_LOOP=false``; a
temporary journal; every other setting at its default), while a ``websockets`` client in this
process receives ``/ws/results``.

The script: a blank scene 1 s; code A at 200 mm 1.5 s; A moving 200 -> 300 mm over 1.5 s;
blank 0.5 s; code B at 320 mm 1.5 s; B replaced by code C at 160 mm 1.5 s (7.5 s, 225 frames
at 30 fps). A quick run (``--quick``) follows :data:`QUICK_SCRIPT`: the same events, each code
in view 1 s instead of 1.5 (6 s, 180 frames at 30 fps), with 8 cold frames instead of 20.
Recordings (:data:`SPECS`):

paper-sim   512 x 512 at 30 fps, 200 mm symbols, Gaussian noise at 25 dB against the fringe
            signal, 12-bit, 16-bit PNG frames (what the replay reads today)
dfm         the DFM 37UX178's full 3072 x 2048 sensor at 30 fps, 180 mm symbols, the same noise
            and ADC, ``.npy`` frames so the replay is not bound by PNG decoding
dfm-60      the same camera at its 8-bit rate, 60 fps: the same scenes and 25 dB noise,
            quantised to 8 bits, ``uint8`` ``.npy`` frames (the replay delivers them as
            ``Mono8``; the manifest's camera says ``bit_depth`` 8)

A quick run replays paper-sim and dfm-60 once each (:data:`QUICK_RECORDINGS`); a full run
paper-sim with three seeds, dfm and dfm-60.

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
frames, no hint, per stage, in this process after a warm-up scan (and a few frames of the
run's first DFM recording).

Prints the table (measure | value | target) and writes ``results.json`` and
``report.md``.

``--two-codes`` replays only a recording of two codes side by side at two depths (180 and
300 mm; blank 1 s, both codes 10 s, blank 0.5 s) and reports, besides the figures
above, how soon every code's result carries its own distance (the per-code measurement runs
off the critical path), how many results keep it, and each code's error against its own
truth beside the error each would have had at the frame's one distance; it writes
``two_codes.json`` and ``two_codes.md``. The figures depend on what else the machine runs: results carry the load.

The parts, by concern: :mod:`.live_recording` (the scripts and the recordings),
:mod:`.live_client` (the server and the websocket client), :mod:`.live_analysis` (the figures),
:mod:`.live_report` (the tables); this module runs them as the registry's protocol and as a
command, and its names stay importable from here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from fzascan.bench.common import machine
from fzascan.bench.harness import free_port, get_health
from fzascan.bench.live_analysis import (
    analyse,
    cold_scans,
    cold_scans_recording,
    entries_of,
    per_code_figures,
)
from fzascan.bench.live_client import (
    CLOCK_TICK_S,
    Capture,
    machine_busy_s,
    process_cpu_s,
    replay,
)
from fzascan.bench.live_recording import (
    BITS,
    EXPOSURE,
    FULL_PAPER_SIM_REPEATS,
    GENERATOR_VERSION,
    QUICK_RECORDINGS,
    QUICK_SCRIPT,
    SCRIPT,
    SNR_DB,
    SPECS,
    TWO_CODES_FPS,
    TWO_CODES_MM,
    TWO_CODES_SCRIPT_S,
    TWO_CODES_SIDE_MM,
    RecordingSpec,
    Segment,
    clean_adu,
    make_recording,
    make_two_code_recording,
    noisy_frame,
    payload_of,
    plan,
    spec_of,
    specs,
    two_code_scene,
)
from fzascan.bench.live_report import (
    TARGETS,
    report_lines,
    runs_text,
    script_text,
    table_lines,
    two_codes_lines,
)
from fzascan.bench.registry import Context, Protocol
from fzascan.drivers.recording import read_recording

__all__ = [
    "BITS",
    "CLOCK_TICK_S",
    "EXPOSURE",
    "FULL_PAPER_SIM_REPEATS",
    "GENERATOR_VERSION",
    "PROTOCOLS",
    "QUICK_RECORDINGS",
    "QUICK_SCRIPT",
    "ROOT",
    "SCRIPT",
    "SEED_BASE",
    "SNR_DB",
    "SPECS",
    "TARGETS",
    "TWO_CODES_FPS",
    "TWO_CODES_MM",
    "TWO_CODES_SCRIPT_S",
    "TWO_CODES_SIDE_MM",
    "Capture",
    "LiveSize",
    "RecordingSpec",
    "Segment",
    "analyse",
    "clean_adu",
    "cold_scans",
    "cold_scans_recording",
    "entries_of",
    "free_port",
    "get_health",
    "machine_busy_s",
    "main",
    "main_two_codes",
    "make_recording",
    "make_two_code_recording",
    "noisy_frame",
    "payload_of",
    "per_code_figures",
    "plan",
    "process_cpu_s",
    "replay",
    "report",
    "report_lines",
    "run",
    "run_protocol",
    "run_recording",
    "run_two_codes",
    "runs_text",
    "script_text",
    "spec_of",
    "specs",
    "table_lines",
    "two_code_scene",
    "two_codes_lines",
]

ROOT = Path(__file__).resolve().parents[1]
#: Seeds of this benchmark's own (offset by ``--seed``), apart from the tests' and the other
#: benchmarks'.
SEED_BASE = 913_000


# -- the protocol ----------------------------------------------------------------------------
def run_recording(spec: RecordingSpec, seed: int, cache_dir: Path) -> dict[str, Any]:
    path, info = make_recording(spec, seed, cache_dir)
    truths = [dict(f.truth or {}) for f in read_recording(path).frames]
    with tempfile.TemporaryDirectory(prefix="fzascan-live-") as tmp:
        t = time.perf_counter()
        cap, settings = replay(path, info["duration_s"], Path(tmp))
        replay_s = time.perf_counter() - t
    out = analyse(cap, truths, fps=spec.fps, recording_duration_s=info["duration_s"])
    return {"recording": {**info, "path": str(path)}, "service": settings, "replay_s": replay_s, **out}


@dataclasses.dataclass(frozen=True)
class LiveSize:
    """How often the paper-sim recording is replayed (each with a seed of its own; the DFM
    recordings, 2.3-2.8 GB each, once), whether the run is a quick one (:data:`QUICK_RECORDINGS`
    on the quick script), and the fresh frames of the cold-scan figure."""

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
    *,
    cache_dir: Path | None = None,
    recordings: Sequence[str] | None = None,
    cold_frames: int | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Every recording of the run replayed (quick: paper-sim and dfm-60 once on the quick
    script; full: paper-sim with three seeds, dfm and dfm-60), or only ``recordings`` (on the
    run's script), and the cold scans, the DFM's on the first DFM recording replayed;
    ``progress.update()`` after each step, if given."""
    size = PROTOCOLS[0].size(quick)
    cache_dir = cache_dir or Path("bench-out/live/recordings")
    names = list(recordings or specs(size.quick_script))
    chosen = {name: spec_of(name, size.quick_script) for name in names}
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
        if chosen[name].camera == "dfm37ux178" and "cold_scan_dfm" not in out:
            t_cold = time.perf_counter()
            rec = out["recordings"][name]["recording"]
            truths = [dict(f.truth or {}) for f in read_recording(rec["path"]).frames]
            out["cold_scan_dfm"] = {**cold_scans_recording(Path(rec["path"]), truths), "recording": name}
            steps[f"{name}: cold scans"] = time.perf_counter() - t_cold
    out["wall_s"] = time.perf_counter() - t
    out["steps_s"] = steps
    return out


def run_protocol(ctx: Context, size: LiveSize) -> dict[str, Any]:
    """The registry's entry: in this process, in real time (never on the batch engine)."""
    steps = 1 + sum(size.repeats(name) for name in specs(size.quick_script))
    progress = ctx.progress(steps, "step")
    try:
        return run(
            ctx.quick,
            ctx.seed,
            cache_dir=ctx.out / "recordings",
            recordings=None,
            cold_frames=size.cold_frames,
            progress=progress,
        )
    finally:
        progress.close()


def report(results: dict[str, Any]) -> list[str]:
    return ["## Live scanning, end to end (bench.live)", "", *report_lines(results)]


def run_two_codes(seed: int, cache_dir: Path) -> dict[str, Any]:
    """The two-code recording replayed in real time through the service, as the others."""
    path, info = make_two_code_recording(SEED_BASE + seed + 16_000, cache_dir)
    truths = [dict(f.truth or {}) for f in read_recording(path).frames]
    with tempfile.TemporaryDirectory(prefix="fzascan-live-") as tmp:
        cap, settings = replay(path, info["duration_s"], Path(tmp))
    out = analyse(cap, truths, fps=TWO_CODES_FPS, recording_duration_s=info["duration_s"])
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


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="fzascan.bench.live", description="camera-rate live scanning, end to end"
    )
    parser.add_argument(
        "--quick", action="store_true", help="paper-sim and dfm-60 once, on the quick script (about a minute)"
    )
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
    results["live"] = run(
        args.quick,
        args.seed,
        cache_dir=args.out / "recordings",
        recordings=args.recording,
        cold_frames=args.cold_frames,
    )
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
        "scripted recordings replayed in real time through fzascan serve to a websocket client; "
        + runs_text(),
        run_protocol,
        report,
        # quick: paper-sim and dfm-60 once on the quick script; the cold-scan median over 8
        # fresh frames (each QR version, 150-350 mm) instead of 20
        quick=LiveSize(paper_sim_repeats=1, cold_frames=8, quick_script=True),
        full=LiveSize(paper_sim_repeats=FULL_PAPER_SIM_REPEATS),
        engine=False,
    ),
)


if __name__ == "__main__":
    raise SystemExit(main())
