"""Benchmark of the scanning core: recognition, distance error, speed.

    .venv/bin/python -m bench.core [--quick] [--out DIR] [--seed N]

Protocols
---------
paper-sim   QR versions 1-6 x ECC L/M/Q/H, 200 mm symbols (quiet zone included) at
            150..350 mm (10 mm steps; ``--quick``: 50 mm steps), Gaussian noise at 25 dB
            against the fringe signal, 12-bit. For every frame: the product scan (fast
            focus, 20 ADMM iterations) and its decode; BP decoded at the same distance; the
            W-T-N sweep (100..400 mm, 5 mm) for the reference distance error.
speed       median whole-scan time at 512 x 512, and one ADMM iteration against four real
            FFTs of the same size measured in the same run.
dfm         the full 3072 x 2048 DFM 37UX178 sensor, 18 cm codes at 150..350 mm, scanned
            with automatic binning to the zone plate's resolution limit.
decoders    each decoder alone on the same reconstructions and BP images; the pooled NoG
            against the exact nuclear norm (W-T-N sweep error and metric cost per plane).

Prints tables and writes ``results.json`` (every number, machine, versions, seed).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import scipy
from threadpoolctl import threadpool_limits

from pipeline.admm import ADMMParams, reconstruct
from pipeline.autofocus import sweep
from pipeline.backprop import BackPropagator
from pipeline.operators import irfft2, rfft2
from pipeline.optics import PRESETS
from pipeline.scan import ScanOptions, scan
from pipeline.sim import Scene, qr_scene, render

NOISE = [{"name": "gaussian_noise", "snr_db": 25}, {"name": "quantize", "bits": 12}]


def machine() -> dict[str, Any]:
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "scipy": scipy.__version__,
    }


def make_scene(camera: str, z: float, version: int, ecc: str, side_mm: float, seed: int) -> tuple[Scene, str]:
    payload = f"F{version}{ecc}{int(z)}-{seed % 100:02d}"  # fits a version 1-H symbol
    return qr_scene(payload, z, version, ecc, side_mm, camera, NOISE, seed), payload


def percent(values: list[bool] | list[float]) -> float:
    return 100.0 * float(np.mean(values)) if values else float("nan")


def run_paper_sim(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    distances = list(range(150, 351, 50 if quick else 10))
    rows: list[dict[str, Any]] = []
    options = ScanOptions(decode_backprop=True, keep_images=False)
    for version in range(1, 7):
        for ecc in "LMQH":
            for z in distances:
                frame_seed = seed * 100_000 + version * 10_000 + "LMQH".index(ecc) * 1000 + z
                scene, payload = make_scene("paper-sim", float(z), version, ecc, 200.0, frame_seed)
                frame, _ = render(scene)
                result = scan(frame, cam, options)
                ref = sweep(BackPropagator(frame, cam), "wtn", (100.0, 400.0), 5.0)
                rows.append(
                    {
                        "version": version,
                        "ecc": ecc,
                        "distance_mm": z,
                        "admm_ok": payload in [c.text for c in result.codes],
                        "bp_ok": payload in [c.text for c in (result.backprop_codes or [])],
                        "fast_distance_mm": result.focus.distance_mm,
                        "refined_distance_mm": result.distance_mm,
                        "fast_planes": result.focus.planes_evaluated,
                        "fast_strategy": result.focus.strategy,
                        "sweep_distance_mm": ref.distance_mm,
                        "scan_ms": result.timings_ms["total"] - result.timings_ms.get("decode_backprop", 0.0),
                        "timings_ms": result.timings_ms,
                    }
                )
    fast_err = [abs(r["fast_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    refined_err = [abs(r["refined_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    sweep_err = [abs(r["sweep_distance_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    by_distance = {
        z: {
            "admm_pct": percent([r["admm_ok"] for r in rows if r["distance_mm"] == z]),
            "bp_pct": percent([r["bp_ok"] for r in rows if r["distance_mm"] == z]),
        }
        for z in distances
    }
    stages = {
        s: statistics.median(r["timings_ms"].get(s, 0.0) for r in rows)
        for s in ("bin", "fft", "focus", "admm", "decode", "refine")
    }
    return {
        "frames": len(rows),
        "admm_recognition_pct": percent([r["admm_ok"] for r in rows]),
        "bp_recognition_pct": percent([r["bp_ok"] for r in rows]),
        "sweep_wtn_error_pct": {"mean": percent(sweep_err), "max": 100 * max(sweep_err)},
        "fast_wtn_error_pct": {"mean": percent(fast_err), "max": 100 * max(fast_err)},
        "refined_error_pct": {"mean": percent(refined_err), "max": 100 * max(refined_err)},
        "fast_planes": {
            "mean": float(np.mean([r["fast_planes"] for r in rows])),
            "max": max(r["fast_planes"] for r in rows),
        },
        "fast_fallbacks": sum(r["fast_strategy"] != "fast" for r in rows),
        "scan_ms": {
            "median": statistics.median(r["scan_ms"] for r in rows),
            "p90": float(np.percentile([r["scan_ms"] for r in rows], 90)),
        },
        "stage_median_ms": stages,
        "by_distance": by_distance,
        "rows": rows,
    }


def _best_of(fn: Any, repeats: int) -> list[float]:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return times


def run_speed(repeats: int, seed: int) -> dict[str, Any]:
    cam = PRESETS["paper-sim"]
    scene, _ = make_scene("paper-sim", 250.0, 3, "M", 200.0, seed)
    frame, _ = render(scene)
    x = np.ascontiguousarray(frame, dtype=np.float32)
    spec = rfft2(x)
    its = 20

    def four_ffts() -> None:
        for _ in range(10):
            rfft2(x)
            rfft2(x)
            irfft2(spec, x.shape)
            irfft2(spec, x.shape)

    def admm_full() -> None:
        reconstruct(frame, cam, 250.0, ADMMParams(iterations=its))

    def admm_setup() -> None:
        reconstruct(frame, cam, 250.0, ADMMParams(iterations=0))

    admm_full()  # warm caches and FFT plans
    admm_setup()
    four_ffts()
    ratios, per_iter, floor = [], [], []
    for _ in range(repeats):
        f4 = min(_best_of(four_ffts, 3)) / 10
        full = min(_best_of(admm_full, 3))
        setup = min(_best_of(admm_setup, 3))
        it = (full - setup) / its
        ratios.append(it / f4)
        per_iter.append(it * 1e3)
        floor.append(f4 * 1e3)
    scans = [scan(frame, cam, ScanOptions(keep_images=False)).timings_ms["total"] for _ in range(repeats * 3)]
    return {
        "shape": list(x.shape),
        "admm_iteration_ms": statistics.median(per_iter),
        "four_real_ffts_ms": statistics.median(floor),
        "admm_iteration_over_four_ffts": statistics.median(ratios),
        "ratio_spread": [min(ratios), max(ratios)],
        "scan_ms_median": statistics.median(scans),
        "scan_ms_spread": [min(scans), max(scans)],
    }


def run_dfm(quick: bool, seed: int) -> dict[str, Any]:
    cam = PRESETS["dfm37ux178"]
    distances = [150, 250, 350] if quick else [150, 200, 250, 300, 350]
    versions = [2, 4, 6] if quick else [1, 2, 3, 4, 5, 6]
    rows: list[dict[str, Any]] = []
    for z in distances:
        for version in versions:
            scene, payload = make_scene(
                "dfm37ux178", float(z), version, "M", 180.0, seed * 1000 + z + version
            )
            frame, _ = render(scene)
            frame = frame.astype(np.uint16)
            result = scan(frame, cam, ScanOptions(keep_images=False))
            rows.append(
                {
                    "distance_mm": z,
                    "version": version,
                    "ok": payload in [c.text for c in result.codes],
                    "found_mm": result.distance_mm,
                    "binning": result.binning,
                    "planes": result.focus.planes_evaluated,
                    "scan_ms": result.timings_ms["total"],
                    "timings_ms": result.timings_ms,
                }
            )
    err = [abs(r["found_mm"] - r["distance_mm"]) / r["distance_mm"] for r in rows]
    return {
        "frames": len(rows),
        "shape": list(cam.shape),
        "recognition_pct": percent([r["ok"] for r in rows]),
        "distance_error_pct": {"mean": percent(err), "max": 100 * max(err)},
        "binning": sorted({r["binning"] for r in rows}),
        "scan_ms": {
            "median": statistics.median(r["scan_ms"] for r in rows),
            "max": max(r["scan_ms"] for r in rows),
        },
        "rows": rows,
    }


def run_decoders_and_nog(quick: bool, seed: int) -> dict[str, Any]:
    """Each decoder alone on the same reconstructions and back propagations; and the
    pooled NoG against the exact one (focus error of the W-T-N sweep, cost per plane)."""
    from pipeline import metrics as M
    from pipeline.decode import DECODERS, decode, zxing_available

    cam = PRESETS["paper-sim"]
    names = [n for n in DECODERS if n != "zxing" or zxing_available()]
    distances = [150, 200, 250, 300, 350] if quick else list(range(150, 351, 25))
    hits: dict[str, list[bool]] = {f"{stage}:{n}": [] for stage in ("admm", "bp") for n in names}
    nog_err: dict[str, list[float]] = {"wtn": [], "wtn-exact": []}
    plane_ms: dict[str, list[float]] = {"nog": [], "nog-exact": [], "tog": []}
    for version in range(1, 7):
        for ecc in "LH" if quick else "LMQH":
            for z in distances:
                scene, payload = make_scene(
                    "paper-sim", float(z), version, ecc, 200.0, seed * 7919 + version * 97 + z
                )
                frame, _ = render(scene)
                result = scan(frame, cam, ScanOptions())
                for stage, image in (("admm", result.reconstruction), ("bp", result.backprop)):
                    assert image is not None  # keep_images is on
                    for n in names:
                        hits[f"{stage}:{n}"].append(payload in [c.text for c in decode(image, (n,))])
                bp = BackPropagator(frame, cam)
                for metric in nog_err:
                    found = sweep(bp, metric, (100.0, 400.0), 5.0).distance_mm
                    nog_err[metric].append(abs(found - z) / z)
                plane = bp.refocus(float(z))
                for metric in plane_ms:
                    plane_ms[metric].append(1e3 * min(_best_of(lambda m=metric, p=plane: M.METRICS[m](p), 3)))
    return {
        "frames": len(next(iter(hits.values()))),
        "recognition_pct": {k: percent(v) for k, v in hits.items()},
        "wtn_sweep_error_pct": {k: {"mean": percent(v), "max": 100 * max(v)} for k, v in nog_err.items()},
        "metric_ms_per_plane": {k: statistics.median(v) for k, v in plane_ms.items()},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="scanning-core benchmark")
    parser.add_argument("--quick", action="store_true", help="fewer distances and frames")
    parser.add_argument("--out", type=Path, default=Path("bench-out/core"))
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--only", choices=("paper-sim", "speed", "dfm", "decoders"), action="append")
    args = parser.parse_args(argv)
    # as inside scan(): single-threaded BLAS, so that a busy machine cannot make
    # OpenBLAS's spinning threads dominate the timings
    with threadpool_limits(limits=1, user_api="blas"):
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    only = set(args.only or ("paper-sim", "speed", "dfm", "decoders"))
    results: dict[str, Any] = {"machine": machine(), "seed": args.seed, "quick": args.quick}
    t0 = time.perf_counter()
    if "speed" in only:
        s = results["speed"] = run_speed(3 if args.quick else 15, args.seed)
        print("\n## Speed at 512 x 512 (paper-sim)")
        print("| quantity | value |\n|---|---|")
        print(f"| whole scan, median (fast focus, 20 ADMM its) | {s['scan_ms_median']:.0f} ms |")
        print(f"| one ADMM iteration | {s['admm_iteration_ms']:.2f} ms |")
        print(f"| four real FFTs, same run | {s['four_real_ffts_ms']:.2f} ms |")
        print(f"| ADMM iteration / four FFTs | {s['admm_iteration_over_four_ffts']:.2f} |")
    if "paper-sim" in only:
        p = results["paper_sim"] = run_paper_sim(args.quick, args.seed)
        print(f"\n## paper-sim: QR v1-6 x L/M/Q/H, 150-350 mm, 25 dB, 12-bit ({p['frames']} frames)")
        print("| quantity | value |\n|---|---|")
        print(f"| ADMM recognition | {p['admm_recognition_pct']:.1f} % |")
        print(f"| BP recognition | {p['bp_recognition_pct']:.1f} % |")
        print(
            f"| W-T-N sweep distance error, mean / max | {p['sweep_wtn_error_pct']['mean']:.2f} / {p['sweep_wtn_error_pct']['max']:.2f} % |"
        )
        print(
            f"| fast search distance error, mean / max | {p['fast_wtn_error_pct']['mean']:.2f} / {p['fast_wtn_error_pct']['max']:.2f} % |"
        )
        print(
            f"| refined by the decoded code's shadow, mean / max | {p['refined_error_pct']['mean']:.2f} / {p['refined_error_pct']['max']:.2f} % |"
        )
        print(
            f"| fast search planes, mean / max | {p['fast_planes']['mean']:.1f} / {p['fast_planes']['max']} |"
        )
        print(f"| fast search fallbacks to the sweep | {p['fast_fallbacks']} |")
        print(f"| scan time median / p90 | {p['scan_ms']['median']:.0f} / {p['scan_ms']['p90']:.0f} ms |")
        print(
            "| stage medians (ms) | "
            + ", ".join(f"{k} {v:.1f}" for k, v in p["stage_median_ms"].items())
            + " |"
        )
        print("\n| distance (mm) | ADMM % | BP % |\n|---|---|---|")
        for z, v in p["by_distance"].items():
            print(f"| {z} | {v['admm_pct']:.0f} | {v['bp_pct']:.0f} |")
    if "dfm" in only:
        d = results["dfm"] = run_dfm(args.quick, args.seed)
        print(
            f"\n## dfm37ux178 full sensor {d['shape'][1]} x {d['shape'][0]}, 18 cm codes ({d['frames']} frames)"
        )
        print("| quantity | value |\n|---|---|")
        print(f"| recognition | {d['recognition_pct']:.1f} % |")
        print(
            f"| distance error, mean / max | {d['distance_error_pct']['mean']:.2f} / {d['distance_error_pct']['max']:.2f} % |"
        )
        print(f"| binning | {d['binning']} |")
        print(f"| scan time median / max | {d['scan_ms']['median']:.0f} / {d['scan_ms']['max']:.0f} ms |")
    if "decoders" in only:
        q = results["decoders"] = run_decoders_and_nog(args.quick, args.seed)
        print(f"\n## Each decoder alone, paper-sim ({q['frames']} frames)")
        print("| stage:decoder | recognition |\n|---|---|")
        for k, v in q["recognition_pct"].items():
            print(f"| {k} | {v:.1f} % |")
        print("\n## NoG: pooled (default) against exact")
        print("| metric | W-T-N sweep error mean / max | metric ms per 512^2 plane |\n|---|---|---|")
        for metric, nog in (("wtn", "nog"), ("wtn-exact", "nog-exact")):
            e = q["wtn_sweep_error_pct"][metric]
            print(f"| {metric} | {e['mean']:.2f} / {e['max']:.2f} % | {q['metric_ms_per_plane'][nog]:.2f} |")
        print(f"| (tog alone) | | {q['metric_ms_per_plane']['tog']:.2f} |")
    results["wall_s"] = time.perf_counter() - t0
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1, default=float))
    print(f"\nwrote {args.out / 'results.json'} ({results['wall_s']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
