"""What one cold scan costs, stage by stage, on one core and on two.

    .venv/bin/python -m fzascan.bench.coldscan [--frames N] [--rounds R] [--seed S] [--out DIR]

A cold scan (``fzascan scan``, ``POST /scan``, the first frame of a new code) has no hint and
no warm start. Its thread has the machine to itself, so it hands half of the focus search's
coarse planes, of ADMM's elementwise passes and of the shadow fit's Gram nodes to a second
core (:mod:`pipeline.cores`); a thread whose FFT worker count is 1 (the service's scan
threads, the batch workers) does all of it itself. This scans the same fresh frames (QR v1-6,
160-340 mm, 25 dB, 12-bit, ``paper-sim`` 512 x 512) both ways, in full and without the shadow
fit and the decoders' cross-check, alternating the variants ``--rounds`` times so that a
change of the machine's load falls on all of them; it prints stage medians, decoded frames
and the mean distance error, and writes ``coldscan.json``. The two ways must give the same
codes and distances (the table says so).

Beside it, what a new user meets: ``fzascan scan`` run as a command on fresh frame files
(``cli_frames`` of them in one run; the command prints a line per file as it goes, so the
median gap between two lines is the time one more frame takes, the startup and the first
scan's warm-up aside), and one full DFM 37UX178 frame (3072 x
2048) scanned both in this process (its time) and as ``fzascan scan`` (the command's peak
resident memory, from the kernel's accounting of that child process alone), as is a 512 x
512 frame. ``fzascan bench --protocol coldscan`` runs all of it.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.bench.common import machine, make_scene
from fzascan.bench.registry import Context, Protocol
from fzascan.drivers.frame_files import write_frame
from fzascan.pipeline import kernels, operators
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan, single_threaded_blas
from fzascan.pipeline.sim import render

VARIANTS = {
    "full": ScanOptions(keep_images=False),
    # what `fzascan scan --no-distance-fit --no-cross-check` runs
    "no fit, no cross-check": ScanOptions(keep_images=False, refine_distance=False, confirm=False),
}
CORES = {"one core": 1, "two cores": None}  # the thread's FFT worker count: 1 means no helper


def frames(count: int, seed: int) -> list[tuple[Any, str, float]]:
    cam = PRESETS["paper-sim"]
    out = []
    for i in range(count):
        z = 160.0 + 180.0 * i / max(count - 1, 1)
        scene, payload = make_scene(
            cam.name, z=z, version=1 + i % 6, ecc="MQ"[i % 2], side_mm=200.0, seed=seed + i
        )
        out.append((render(scene)[0], payload, z))
    return out


def run(count: int, rounds: int, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    images = frames(count, seed)
    kernels.warm_up()
    single_threaded_blas()
    timings: dict[tuple[str, str], list[dict[str, float]]] = {}
    answers: dict[tuple[str, str], list[tuple[list[str], float]]] = {}
    for options in VARIANTS.values():  # plans and caches, both ways
        for workers in CORES.values():
            operators.set_thread_fft_workers(workers)
            scan(images[0][0], cam, options)
    try:
        for _ in range(rounds):
            for variant, options in VARIANTS.items():
                for cores, workers in CORES.items():
                    operators.set_thread_fft_workers(workers)
                    for frame, _, _ in images:
                        result = scan(frame, cam, options)
                        timings.setdefault((variant, cores), []).append(result.timings_ms)
                        answers.setdefault((variant, cores), []).append(
                            ([c.text for c in result.codes], result.distance_mm)
                        )
    finally:
        operators.set_thread_fft_workers(None)
    rows = []
    for (variant, cores), times in timings.items():
        first = answers[(variant, cores)][:count]
        stages = sorted({k for t in times for k in t} - {"total"})
        rows.append(
            {
                "scan": variant,
                "cores": cores,
                "frames": count,
                "scans": len(times),
                "decoded": sum(
                    texts == [payload] for (texts, _), (_, payload, _) in zip(first, images, strict=True)
                ),
                "mean_distance_error_pct": round(
                    100
                    * statistics.mean(
                        abs(z - truth) / truth for (_, z), (_, _, truth) in zip(first, images, strict=True)
                    ),
                    3,
                ),
                "same_answer_as_one_core": first == answers[(variant, "one core")][:count],
                "median_ms": {
                    k: round(statistics.median(t.get(k, 0.0) for t in times), 1) for k in [*stages, "total"]
                },
            }
        )
    return {
        "machine": machine(),
        "fft_backend": operators.FFT_BACKEND,
        "seed": seed,
        "rounds": rounds,
        "rows": rows,
    }


def dfm_frame(seed: int, z: float = 250.0) -> tuple[Any, str]:
    """A full-sensor DFM frame with one 18 cm code at ``z`` (16-bit ADU)."""
    scene, payload = make_scene("dfm37ux178", z=z, version=3, ecc="M", side_mm=180.0, seed=seed)
    return render(scene)[0].astype(np.uint16), payload


#: ``fzascan scan`` run through its ``main`` in a fresh interpreter that reports, on exit,
#: its peak resident memory (``VmHWM``: the high-water mark of the memory the command's own
#: program mapped; the kernel's ``ru_maxrss`` of a child also counts the parent's pages a
#: fork shared before the exec)
_RUN_AND_REPORT = """
import re, sys
from fzascan.cli import main
code = main(sys.argv[1:])
status = open("/proc/self/status").read()
print("peak-rss-kib", re.search(r"VmHWM:\\s+(\\d+)", status).group(1), file=sys.stderr)
sys.exit(code)
"""


def _command(files: list[Path], camera: str) -> tuple[float, list[float], float, list[dict[str, Any]]]:
    """``fzascan scan --json`` of ``files`` as a child process: its wall time (s), the times
    (s, since the start) at which each file's line arrived, its own peak resident memory (MB)
    and its lines. The command prints and flushes a line per file, so the gap between two
    lines is what one more file costs it, startup aside."""
    args = ["scan", "--json", "--camera", camera, *map(str, files)]
    arrivals: list[float] = []
    lines: list[dict[str, Any]] = []
    # stderr to a file: a pipe nobody reads while stdout is read could fill and stall the child
    with tempfile.TemporaryFile() as err_file:
        t = time.perf_counter()
        with subprocess.Popen(
            [sys.executable, "-c", _RUN_AND_REPORT, *args], stdout=subprocess.PIPE, stderr=err_file
        ) as proc:
            assert proc.stdout is not None
            for raw in proc.stdout:
                if raw.strip():
                    arrivals.append(time.perf_counter() - t)
                    lines.append(json.loads(raw))
        wall = time.perf_counter() - t
        err_file.seek(0)
        err = err_file.read().decode()
    if proc.returncode != 0:
        raise subprocess.CalledProcessError(proc.returncode, args, stderr=err)
    peak = [line.split()[1] for line in err.splitlines() if line.startswith("peak-rss-kib ")]
    return wall, arrivals, int(peak[-1]) / 1024.0, lines


def command_rows(cli_frames: int, dfm_frames: int, seed: int) -> dict[str, Any]:
    """``fzascan scan`` on fresh files: paper-sim per frame with startup removed, and its peak
    memory; the DFM frame in this process (time) and as the command (peak memory)."""
    images = frames(cli_frames, seed + 1)
    dfm = [dfm_frame(seed + 2 + i) for i in range(dfm_frames)]
    cam = PRESETS["dfm37ux178"]
    with tempfile.TemporaryDirectory(prefix="fzascan-coldscan-") as tmp:
        paths = []
        for i, (frame, _, _) in enumerate(images):
            paths.append(Path(tmp) / f"paper-{i}.png")
            write_frame(paths[-1], np.asarray(frame, dtype=np.uint16))
        dfm_paths = []
        for i, (frame, _) in enumerate(dfm):
            dfm_paths.append(Path(tmp) / f"dfm-{i}.png")
            write_frame(dfm_paths[-1], frame)
        all_s, arrivals, all_mb, lines = _command(paths, "paper-sim")
        dfm_s, _, dfm_mb, dfm_lines = _command(dfm_paths[:1], "dfm37ux178")
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    per_frame_ms = statistics.median(gaps) * 1e3 if gaps else None
    decoded = sum(
        [c["text"] for c in line.get("codes", [])] == [payload]
        for line, (_, payload, _) in zip(lines, images, strict=False)
    )
    in_process: list[dict[str, Any]] = []
    scan(dfm[0][0], cam, ScanOptions(keep_images=False))  # plans and caches at the binned size
    for frame, payload in dfm:
        result = scan(frame, cam, ScanOptions(keep_images=False))
        in_process.append(
            {
                "ms": result.timings_ms["total"],
                "decoded": [c.text for c in result.codes] == [payload],
                "binning": result.binning,
                "timings_ms": result.timings_ms,
            }
        )
    return {
        "cli": {
            "frames": cli_frames,
            "all_files_s": round(all_s, 2),
            "first_line_s": round(arrivals[0], 2) if arrivals else None,
            "per_frame_ms": None if per_frame_ms is None else round(per_frame_ms, 1),
            "decoded": decoded,
            "peak_rss_mb": round(all_mb, 1),
        },
        "dfm": {
            "shape": list(cam.shape),
            "frames": dfm_frames,
            "median_ms": round(statistics.median(r["ms"] for r in in_process), 1),
            "decoded": sum(r["decoded"] for r in in_process),
            "binning": in_process[0]["binning"],
            "stage_ms": {
                k: round(statistics.median(r["timings_ms"].get(k, 0.0) for r in in_process), 1)
                for k in in_process[0]["timings_ms"]
            },
            "command_s": round(dfm_s, 2),
            "command_decoded": bool(dfm_lines and dfm_lines[0].get("codes")),
            "peak_rss_mb": round(dfm_mb, 1),
        },
    }


def table(result: dict[str, Any]) -> str:
    lines = [
        "| scan | cores | decoded | mean distance error | same answer as one core | stage medians, ms | total ms |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in result["rows"]:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["median_ms"].items() if k != "total")
        lines.append(
            f"| {r['scan']} | {r['cores']} | {r['decoded']}/{r['frames']} | {r['mean_distance_error_pct']:.2f} % | "
            f"{'yes' if r['same_answer_as_one_core'] else 'NO'} | {stages} | {r['median_ms']['total']:.1f} |"
        )
    commands = result.get("commands")
    if commands is not None:
        c, d = commands["cli"], commands["dfm"]
        per = "n/a" if c["per_frame_ms"] is None else f"{c['per_frame_ms']:.0f}"
        if c.get("first_line_s") is None:  # a report written before the command's lines were timed one by one
            how = f"startup removed: {c['all_files_s']:.2f} s for {c['frames']} files less {c['one_file_s']:.2f} s for one"
        else:
            how = (
                f"one command: {c['all_files_s']:.2f} s, the first file's line after {c['first_line_s']:.2f} s; "
                "per frame: the median gap between two files' lines"
            )
        stages = ", ".join(f"{k} {v:.1f}" for k, v in d["stage_ms"].items() if k != "total")
        lines += [
            "",
            "| what | frames | decoded | per frame (ms) | peak RSS (MB) |",
            "|---|---|---|---|---|",
            f"| `fzascan scan` of paper-sim 512 x 512 files ({how}) | "
            f"{c['frames']} | {c['decoded']}/{c['frames']} | "
            f"{per} | {c['peak_rss_mb']:.0f} |",
            f"| DFM {d['shape'][1]} x {d['shape'][0]} in this process (binning {d['binning']}; {stages}) | "
            f"{d['frames']} | {d['decoded']}/{d['frames']} | {d['median_ms']:.0f} | |",
            f"| `fzascan scan` of one DFM file (the whole command: {d['command_s']:.2f} s) | 1 | "
            f"{int(d['command_decoded'])}/1 | | {d['peak_rss_mb']:.0f} |",
        ]
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class ColdSize:
    """``frames`` fresh paper-sim frames ``rounds`` times each way, ``cli_frames`` files for
    ``fzascan scan``, ``dfm_frames`` full DFM frames."""

    frames_: int
    rounds: int
    cli_frames: int
    dfm_frames: int

    @property
    def frames(self) -> int:
        return (
            self.frames_ * self.rounds * len(VARIANTS) * len(CORES)
            + self.cli_frames
            + 1
            + 2 * self.dfm_frames
        )


def run_protocol(ctx: Context, size: ColdSize) -> dict[str, Any]:
    progress = ctx.progress(2, "part")
    try:
        result = run(size.frames_, size.rounds, 9_700_000 + ctx.seed)
        progress.update()
        result["commands"] = command_rows(size.cli_frames, size.dfm_frames, 9_800_000 + ctx.seed)
        progress.update()
    finally:
        progress.close()
    return result


def report_protocol(section: dict[str, Any]) -> list[str]:
    return [
        "## Cold scans: stage by stage, one core and two; `fzascan scan` as a command; the DFM frame",
        "",
        f"FFT backend {section['fft_backend']}; fresh frames (seed {section['seed']}), "
        f"{section['rounds']} round(s) alternating the variants.",
        "",
        *table(section).splitlines(),
    ]


PROTOCOLS = (
    Protocol(
        "coldscan",
        "one cold scan stage by stage on one core and two, fzascan scan per frame, the DFM frame, peak RSS",
        run_protocol,
        report_protocol,
        quick=ColdSize(4, 1, 6, 1),
        full=ColdSize(16, 2, 8, 2),
        engine=False,
    ),
)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.coldscan", description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=9_700_000)
    parser.add_argument("--out", type=Path, default=Path("bench-out/coldscan"))
    args = parser.parse_args(argv)
    if args.frames < 1 or args.rounds < 1:
        parser.error("--frames and --rounds must be at least 1")
    result = run(args.frames, args.rounds, args.seed)
    print(f"load average {os.getloadavg()[0]:.1f}, FFT backend {result['fft_backend']}\n")
    print(table(result))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "coldscan.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out / 'coldscan.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
