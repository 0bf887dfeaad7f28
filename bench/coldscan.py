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
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
from pathlib import Path
from typing import Any

from fzascan.bench.common import machine, make_scene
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
        scene, payload = make_scene(cam.name, z, 1 + i % 6, "MQ"[i % 2], 200.0, seed + i)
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
    return "\n".join(lines)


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
