"""Batch re-scanning on Dask against the serial scan: frames per second, startup not counted.

    .venv/bin/python -m fzascan.bench.batch [--frames 24] [--workers 1,2,all] [--repeats 3] [--out DIR]

Renders a recording of ``frames`` paper-sim frames (QR versions 1-6, 150-350 mm, 25 dB,
12-bit, truth in the manifest), then alternates, ``repeats`` times:

serial  what ``fzascan scan`` does: one process scanning the frames one after the other
        (FFTs on every core), after one warm-up scan;
batch   ``fzascan batch``'s engine (service.batch.run_batch) on a LocalCluster of ``workers``
        single-threaded processes, each warmed up by one scan before the clock starts;
        every worker count of ``--workers`` (default 1, 2 and one per core: how the
        per-frame throughput scales with the local workers).

Per-frame throughput is frames / wall time of the scanning itself; cluster start and warm-up
are excluded, as they are paid once per batch of weeks of recordings. Alternating the two
shares out the load of a machine used by others; the load average is recorded with every
run. Results of the two must be the same frame by frame (codes and distances).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import tempfile
import time
from pathlib import Path
from typing import Any

from fzascan.bench.common import machine, make_scene
from fzascan.drivers.frame_files import read_frame
from fzascan.drivers.recording import RecordingWriter, read_recording
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import render


def make_recording(root: Path, frames: int) -> Path:
    with RecordingWriter(root, PRESETS["paper-sim"]) as writer:
        for i in range(frames):
            version, ecc = 1 + i % 6, "LMQH"[i % 4]
            z = 150.0 + 200.0 * ((i * 7) % frames) / max(1, frames - 1)
            scene, _ = make_scene("paper-sim", z=z, version=version, ecc=ecc, side_mm=200.0, seed=i)
            frame, truth = render(scene)
            writer.add(frame, 0.1 * i, {"distance_mm": z, "codes": truth["codes"]})
    return root


def serial(recording: Path, options: ScanOptions) -> tuple[float, float, list[Any]]:
    """Wall and CPU seconds (all of this process's threads) for the frames, and what was found."""
    rec = read_recording(recording)
    files = [recording / f.file for f in rec.frames]
    scan(read_frame(files[0]), rec.camera, options)  # warm-up: not counted
    t0, c0 = time.perf_counter(), time.process_time()
    found = []
    for path in files:
        result = scan(read_frame(path), rec.camera, options)
        found.append(([c.text for c in result.codes], result.distance_mm))
    return time.perf_counter() - t0, time.process_time() - c0, found


def _warm(path: str) -> None:
    from fzascan.service.batch import FrameTask, scan_task

    scan_task(FrameTask(path, path, PRESETS["paper-sim"]), ScanOptions(keep_images=False))


def _cpu_s() -> float:
    return time.process_time()


def batch(recording: Path, options: ScanOptions, *, client: Any, tmp: Path) -> tuple[float, float, list[Any]]:
    """Wall seconds, CPU seconds summed over the worker processes, and what was found."""
    from fzascan.service.batch import expand_sources, run_batch

    tasks, errors = expand_sources([str(recording)], None, PRESETS["paper-sim"])
    assert not errors
    client.run(_warm, tasks[0].read_path)  # every worker once: not counted
    out = tmp / f"batch-{time.monotonic_ns()}.jsonl"
    cpu0 = sum(client.run(_cpu_s).values())
    run = run_batch(tasks, options, out=out, client=client, progress_stream=io.StringIO())
    cpu = sum(client.run(_cpu_s).values()) - cpu0
    lines = [json.loads(s) for s in out.read_text().splitlines()]
    assert run.errors == 0 and len(lines) == len(tasks)
    return run.scan_s, cpu, [([c["text"] for c in line["codes"]], line["distance_mm"]) for line in lines]


def worker_counts(text: str, cores: int | None = None) -> list[int]:
    """``--workers``' counts: comma-separated integers or ``all`` (one per core), each once,
    in increasing order."""
    if cores is None:
        cores = os.cpu_count() or 1
    counts = set()
    for part in text.split(","):
        part = part.strip()
        n = cores if part == "all" else int(part)
        if n < 1:
            raise ValueError(f"a worker count must be at least 1, got {part!r}")
        counts.add(n)
    return sorted(counts)


def summarise(runs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per worker count: the median batch throughput and speed-up over the serial scan of the
    same repeats, and the throughput per worker against one worker's (1.0: linear scaling;
    None without a one-worker run)."""
    counts = sorted({r["workers"] for r in runs})
    fps = {n: statistics.median(r["batch_fps"] for r in runs if r["workers"] == n) for n in counts}
    return [
        {
            "workers": n,
            "batch_fps": fps[n],
            "speedup": statistics.median(r["speedup"] for r in runs if r["workers"] == n),
            "per_worker_vs_one": fps[n] / (n * fps[1]) if 1 in fps else None,
        }
        for n in counts
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="fzascan batch on Dask against the serial scan")
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument(
        "--workers", type=worker_counts, default=worker_counts("1,2,all"), help="counts, e.g. 1,2,all"
    )
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path("bench-out/batch"))
    args = parser.parse_args(argv)
    from fzascan.service.batch import make_client

    options = ScanOptions(keep_images=False)
    runs: list[dict[str, Any]] = []
    startup_s: dict[int, float] = {}
    same = True
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        recording = make_recording(tmp / "rec", args.frames)
        for workers in args.workers:
            t_start = time.perf_counter()
            client, cluster = make_client(workers, None)  # fzascan batch's own cluster
            startup_s[workers] = time.perf_counter() - t_start
            try:
                for repeat in range(args.repeats):
                    load = os.getloadavg()[0]
                    s_time, s_cpu, s_found = serial(recording, options)
                    b_time, b_cpu, b_found = batch(recording, options, client=client, tmp=tmp)
                    same = same and s_found == b_found
                    runs.append(
                        {
                            "workers": workers,
                            "repeat": repeat,
                            "load_1min": load,
                            "serial_fps": args.frames / s_time,
                            "batch_fps": args.frames / b_time,
                            "speedup": s_time / b_time,
                            "serial_cpu_ms_per_frame": 1e3 * s_cpu / args.frames,
                            "batch_cpu_ms_per_frame": 1e3 * b_cpu / args.frames,
                            # the serial scan's cores in use: FFTs on every core reach this many
                            "serial_cores_used": s_cpu / s_time,
                            "batch_cores_used": b_cpu / b_time,
                        }
                    )
            finally:
                client.close()
                cluster.close()
    summary = summarise(runs)
    print(f"## fzascan batch on Dask against the serial scan, {args.frames} paper-sim frames")
    print(
        "| workers | repeat | load (1 min) | serial frames/s | batch frames/s | speed-up "
        "| CPU ms/frame serial / batch | cores used serial / batch |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in runs:
        print(
            f"| {r['workers']} | {r['repeat']} | {r['load_1min']:.2f} | {r['serial_fps']:.2f} | {r['batch_fps']:.2f} "
            f"| {r['speedup']:.2f}x | {r['serial_cpu_ms_per_frame']:.0f} / {r['batch_cpu_ms_per_frame']:.0f} "
            f"| {r['serial_cores_used']:.2f} / {r['batch_cores_used']:.2f} |"
        )
    print(
        "\n| workers | median batch frames/s | median speed-up vs serial | per worker vs 1 worker | cluster start (s) |"
    )
    print("|---|---|---|---|---|")
    for row in summary:
        eff = "-" if row["per_worker_vs_one"] is None else f"{row['per_worker_vs_one']:.2f}"
        print(
            f"| {row['workers']} | {row['batch_fps']:.2f} | {row['speedup']:.2f}x | {eff} "
            f"| {startup_s[row['workers']]:.1f} |"
        )
    print(f"\nsame codes and distances frame by frame: {'yes' if same else 'NO'}")
    args.out.mkdir(parents=True, exist_ok=True)
    report = {
        "machine": machine(),
        "frames": args.frames,
        "workers": args.workers,
        "cluster_start_s": startup_s,
        "runs": runs,
        "by_workers": summary,
        "same_results": same,
    }
    (args.out / "results.json").write_text(json.dumps(report, indent=1))
    print(f"wrote {args.out / 'results.json'}")
    return 0 if same else 1


if __name__ == "__main__":
    raise SystemExit(main())
