"""Several codes at several depths in one frame: per-code recognition and distance error.

    python -m fzascan.bench.multicode [--frames N] [--seed N] [--camera NAME] [--out DIR]

Scenes (:func:`two_code_scene`): two 120 mm QR symbols (quiet zone included; versions 1-3,
ECC L/M/Q) side by side, 10-30 mm apart and up to 10 mm off the horizontal axis, at
different distances in 160-340 mm, the farther at least 25 % farther than the nearer (the
nearer on either side at random); Gaussian noise at 25 dB against the fringe signal,
12-bit. Seeds are this benchmark's own (``--seed``, then the frame's index).

Every frame is scanned twice: with one distance for the frame (``per_code_depth=False``:
every code is at the frame's distance, what the scan gave before pipeline.multicode) and
per code (the default: each code's own ``distance_mm``). Reported per mode: the share of
codes decoded and of frames with every code decoded, the per-code distance error (mean,
max; decoded codes), the frame distance's error against the nearer code, and the median
time per frame (relative figures only on a loaded machine). Prints a table and writes
``multicode.json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from fzascan.bench.common import machine, percent
from fzascan.pipeline.optics import PRESETS
from fzascan.pipeline.scan import ScanOptions, scan
from fzascan.pipeline.sim import Scene, SceneObject, render

NOISE: tuple[dict[str, Any], ...] = (
    {"name": "gaussian_noise", "snr_db": 25},
    {"name": "quantize", "bits": 12},
)
SIDE_MM = 120.0
Z_RANGE_MM = (160.0, 340.0)
MIN_RATIO = 1.25
#: Added to ``--seed``: the scenes' random stream is this benchmark's own.
SEED_BASE = 16_316


def two_code_scene(index: int, seed: int = 1, camera: str = "paper-sim") -> Scene:
    """Frame ``index`` of the two-codes scene set (see the module docstring)."""
    rng = np.random.default_rng([SEED_BASE + seed, index])
    z_lo, z_hi = Z_RANGE_MM
    near = float(rng.uniform(z_lo, z_hi / MIN_RATIO))
    far = float(rng.uniform(near * MIN_RATIO, z_hi))
    gap = float(rng.uniform(10.0, 30.0))
    x = 0.5 * (SIDE_MM + gap)
    near_left = bool(rng.random() < 0.5)
    objects = []
    for k, (z, side) in enumerate(((near, -1.0 if near_left else 1.0), (far, 1.0 if near_left else -1.0))):
        version = int(rng.integers(1, 4))
        ecc = "LMQ"[int(rng.integers(3))]
        payload = f"MC{index:03d}{'NF'[k]}{int(rng.integers(10_000)):04d}"
        objects.append(
            SceneObject(
                kind="qr",
                distance_mm=round(z, 1),
                side_mm=SIDE_MM,
                center_mm=(side * x, float(rng.uniform(-10.0, 10.0))),
                payload=payload,
                version=version,
                ecc=ecc,
            )
        )
    return Scene(PRESETS[camera], tuple(objects), NOISE, seed=SEED_BASE + 1000 * seed + index)


def _code_distance(code: dict[str, Any], frame: dict[str, Any]) -> float:
    """The code's own distance where the scan measured it, else the frame's."""
    own = code.get("distance_mm")
    return float(frame["distance_mm"] if own is None else own)


def run(frames: int, seed: int, camera: str) -> dict[str, Any]:
    cam = PRESETS[camera]
    modes = {
        "one-distance": ScanOptions(keep_images=False, per_code_depth=False),
        "per-code": ScanOptions(keep_images=False),
    }
    rows: list[dict[str, Any]] = []
    for index in range(frames):
        scene = two_code_scene(index, seed, camera)
        frame, _ = render(scene)
        if camera != "paper-sim":
            frame = np.clip(frame, 0, 65535).astype(np.uint16)
        row: dict[str, Any] = {
            "index": index,
            "codes": [
                {
                    "distance_mm": o.distance_mm,
                    "version": o.version,
                    "ecc": o.ecc,
                    "center_mm": list(o.center_mm),
                }
                for o in scene.objects
            ],
        }
        for mode, options in modes.items():
            t = time.perf_counter()
            result = scan(frame, cam, options).to_dict(include_curve=False)
            wall_ms = 1e3 * (time.perf_counter() - t)
            found = {c["text"]: c for c in result["codes"]}
            per_code = []
            for obj in scene.objects:
                code = found.get(str(obj.payload))
                z = None if code is None else _code_distance(code, result)
                per_code.append(
                    {
                        "decoded": code is not None,
                        "distance_mm": z,
                        "error_pct": None
                        if z is None
                        else 100.0 * abs(z - obj.distance_mm) / obj.distance_mm,
                        "distance_source": None if code is None else code.get("distance_source"),
                    }
                )
            nearest = min(o.distance_mm for o in scene.objects)
            row[mode] = {
                "codes": per_code,
                "extra_codes": len([t for t in found if t not in {o.payload for o in scene.objects}]),
                "frame_distance_mm": result["distance_mm"],
                "frame_error_pct": 100.0 * abs(result["distance_mm"] - nearest) / nearest,
                "scan_ms": result["timings_ms"]["total"],
                "wall_ms": wall_ms,
            }
        rows.append(row)
        print(
            f"  frame {index:3d}: "
            + ", ".join(f"{c['distance_mm']:.0f} mm" for c in row["codes"])
            + "  |  "
            + "  ".join(
                f"{mode}: "
                + " ".join(
                    "-" if c["error_pct"] is None else f"{c['error_pct']:.2f}%" for c in row[mode]["codes"]
                )
                for mode in modes
            ),
            flush=True,
        )
    summary = {mode: _summary(rows, mode) for mode in modes}
    return {"camera": camera, "frames": frames, "seed": seed, "summary": summary, "rows": rows}


def _summary(rows: list[dict[str, Any]], mode: str) -> dict[str, Any]:
    codes = [c for r in rows for c in r[mode]["codes"]]
    errors = [c["error_pct"] for c in codes if c["error_pct"] is not None]
    return {
        "codes": len(codes),
        "codes_decoded_pct": percent([c["decoded"] for c in codes]),
        "frames_all_decoded_pct": percent([all(c["decoded"] for c in r[mode]["codes"]) for r in rows]),
        "false_codes": sum(r[mode]["extra_codes"] for r in rows),
        "code_error_pct": {
            "mean": float(np.mean(errors)) if errors else None,
            "median": float(np.median(errors)) if errors else None,
            "max": float(np.max(errors)) if errors else None,
            "within_1pct": percent([e <= 1.0 for e in errors]),
        },
        "frame_error_vs_nearest_pct": float(np.mean([r[mode]["frame_error_pct"] for r in rows])),
        "scan_ms_median": statistics.median(r[mode]["scan_ms"] for r in rows),
    }


def report(results: dict[str, Any]) -> str:
    lines = [
        f"two codes at two depths, {results['camera']}, {results['frames']} frames (seed {results['seed']})",
        f"{'mode':<14}{'codes':>8}{'frames':>8}{'mean err':>10}{'max err':>9}{'<=1 %':>8}"
        f"{'frame err':>11}{'false':>7}{'scan ms':>9}",
    ]
    for mode, s in results["summary"].items():
        e = s["code_error_pct"]
        lines.append(
            f"{mode:<14}{s['codes_decoded_pct']:>7.1f}%{s['frames_all_decoded_pct']:>7.1f}%"
            f"{e['mean']:>9.2f}%{e['max']:>8.2f}%{e['within_1pct']:>7.1f}%"
            f"{s['frame_error_vs_nearest_pct']:>10.2f}%{s['false_codes']:>7d}{s['scan_ms_median']:>9.0f}"
        )
    lines.append(
        "codes: share decoded; frames: share with every code decoded; err: per decoded code, against its "
        "own distance; frame err: the frame's distance_mm against the nearer code"
    )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m fzascan.bench.multicode", description=__doc__.split("\n")[0]
    )
    parser.add_argument("--frames", type=int, default=40)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--camera", choices=sorted(PRESETS), default="paper-sim")
    parser.add_argument("--out", type=Path, default=Path("bench-results"))
    args = parser.parse_args(argv)
    if args.frames < 1:
        parser.error("--frames must be at least 1")
    results = {"machine": machine(), **run(args.frames, args.seed, args.camera)}
    text = report(results)
    print(text)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"multicode-{args.camera}.json"
    path.write_text(json.dumps(results, indent=2))
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
