"""FFT backends on this machine: scipy's pocketfft against Intel MKL (mkl_fft), per
transform and per whole scan.

    .venv/bin/python -m fzascan.bench.fft [--out DIR] [--repeats N] [--frames N]

Every transform a scan makes goes through :mod:`pipeline.operators`, which takes MKL where
mkl_fft is installed and pocketfft otherwise (``FZASCAN_FFT_BACKEND``). This measures, in one
run, the float32 real transforms at the scan's sizes (the paper-sim frame, the DFM frame
binned 5x and windowed, the shadow fit's padded grid) with one worker (a service's scan
thread) and all cores (``fzascan scan``), then a whole cold scan of fresh frames with each
backend, in full and without the shadow fit and the decoders' cross-check (the two stages a
cold scan may leave out for time). Prints a table and writes ``fft.json``; best-of-N times, since the machine may be
shared.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.bench.common import machine, timed
from fzascan.pipeline import kernels, operators
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan, single_threaded_blas
from fzascan.pipeline.sim import qr_scene, render

SIZES = {
    "paper-sim 512 x 512": (512, 512),
    "DFM binned 5x 405 x 600": (405, 600),
    "shadow fit 1024 x 1024": (1024, 1024),
}


def _best_ms(fn: Any, repeats: int) -> float:
    return timed(fn, repeats).min


def transforms(backends: list[str], repeats: int) -> list[dict[str, Any]]:
    rows = []
    rng = np.random.default_rng(7)
    for label, shape in SIZES.items():
        x = rng.standard_normal(shape).astype(np.float32)
        for backend in backends:
            operators.set_fft_backend(backend)
            spectrum = operators.rfft2(x)
            for workers in (1, -1):
                operators.set_thread_fft_workers(workers)
                rows.append(
                    {
                        "size": label,
                        "backend": backend,
                        "workers": "1" if workers == 1 else "all",
                        "rfft2_ms": _best_ms(lambda x=x: operators.rfft2(x), repeats),
                        "irfft2_ms": _best_ms(
                            lambda s=spectrum, shape=shape: operators.irfft2(s, shape), repeats
                        ),
                    }
                )
    operators.set_thread_fft_workers(None)
    return rows


def scans(backends: list[str], frames: int) -> list[dict[str, Any]]:
    cam = PRESETS["paper-sim"]
    images = []
    for i in range(frames):
        scene = qr_scene(
            f"FFT-{i}",
            160.0 + 180.0 * i / max(frames - 1, 1),
            version=1 + i % 6,
            ecc="MQ"[i % 2],
            camera=cam,
            effects=[{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}],
            seed=7_300_000 + i,
        )
        images.append((render(scene)[0], f"FFT-{i}", 160.0 + 180.0 * i / max(frames - 1, 1)))
    rows = []
    variants = {
        "full": ScanOptions(keep_images=False),
        # what `fzascan scan --no-distance-fit --no-cross-check` runs
        "no fit, no cross-check": ScanOptions(keep_images=False, refine_distance=False, confirm=False),
    }
    for backend in backends:
        operators.set_fft_backend(backend)
        for name, options in variants.items():
            scan(images[0][0], cam, options)  # plans, caches
            timings: list[dict[str, float]] = []
            decoded = 0
            errors = []
            for frame, payload, z in images:
                result = scan(frame, cam, options)
                decoded += [c.text for c in result.codes] == [payload]
                errors.append(abs(result.distance_mm - z) / z)
                timings.append(result.timings_ms)
            stages = sorted({k for t in timings for k in t})
            rows.append(
                {
                    "backend": backend,
                    "scan": name,
                    "frames": frames,
                    "decoded": decoded,
                    "mean_distance_error_pct": round(100 * statistics.mean(errors), 3),
                    "median_ms": {
                        k: round(statistics.median(t.get(k, 0.0) for t in timings), 2)
                        for k in [*[s for s in stages if s != "total"], "total"]
                    },
                }
            )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="bench.fft", description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, default=Path("bench-out/fft"))
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--frames", type=int, default=8)
    args = parser.parse_args(argv)
    kernels.warm_up()
    single_threaded_blas()
    first = operators.FFT_BACKEND
    backends = ["pocketfft"] + (["mkl"] if first == "mkl" or _has_mkl() else [])
    try:
        result: dict[str, Any] = {
            "machine": machine(),
            "default_backend": first,
            "transforms": transforms(backends, args.repeats),
            "scans": scans(backends, args.frames),
        }
    finally:
        operators.set_fft_backend(first)
    print("| size | backend | workers | rfft2 ms | irfft2 ms |\n|---|---|---|---|---|")
    for r in result["transforms"]:
        print(
            f"| {r['size']} | {r['backend']} | {r['workers']} | {r['rfft2_ms']:.3f} | {r['irfft2_ms']:.3f} |"
        )
    print("\n| backend | scan | decoded | mean distance error | stage medians, ms | total ms |")
    print("|---|---|---|---|---|---|")
    for r in result["scans"]:
        stages = ", ".join(f"{k} {v:.1f}" for k, v in r["median_ms"].items() if k != "total")
        print(
            f"| {r['backend']} | {r['scan']} | {r['decoded']}/{r['frames']} | "
            f"{r['mean_distance_error_pct']:.2f} % | {stages} | {r['median_ms']['total']:.1f} |"
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "fft.json").write_text(json.dumps(result, indent=2))
    print(f"\nwrote {args.out / 'fft.json'}")
    return 0


def _has_mkl() -> bool:
    try:
        operators.set_fft_backend("mkl")
    except ImportError:
        return False
    return True


if __name__ == "__main__":
    raise SystemExit(main())
