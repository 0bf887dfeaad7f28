"""Held-out realistic scenes: what the idealised model loses on real optics, and what
modelling diffraction, noise and calibration buys back.

    .venv/bin/python -m bench.realistic [--quick] [--out DIR] [--seed N]

Scenes (issue 8's acceptance set): the ``paper-sim`` geometry with a binary mask, broadband
light 440-700 nm, the code shown on a monitor (0.25 mm pixels, 80 % fill), ambient light at
half the signal, the true mask distance 2 % longer than the model's, the mask shifted by
50 um, 12-bit quantisation; QR versions 1-6 (ECC cycling L/M/Q/H), 200 mm symbols,
150-350 mm (10 mm steps; ``--quick``: 25 mm). Two noise conditions: Gaussian noise at 25 dB
against the fringe signal, and shot noise at 2e5 photons full scale.

Each frame is scanned by cameras that know more and more of the optics:

geometric     the paper's model (Gabor plate, no band), nominal d
aware         binary mask and the 440-700 nm band in the camera model, nominal d
calibrated    as ``aware``, with d (and the mask offset) from ``fzascan calibrate`` on
              separate frames of a target at 200, 250 and 300 mm

Reported per camera and noise condition: ADMM and BP recognition, distance error (mean and
max), time per frame. Prints tables and writes ``results.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.calibrate import calibrate
from pipeline.optics import PRESETS, CameraModel
from pipeline.scan import ScanOptions, scan
from pipeline.sim import qr_scene, render

from .core import machine, percent

BAND_NM = (440.0, 700.0)
OPTICS = [
    {"name": "binary_mask"},
    {"name": "broadband", "band_nm": list(BAND_NM)},
    {"name": "mask_misalignment", "shift_mm": [0.05, 0.0], "distance_error": 0.02},
    {"name": "display_pixels", "pitch_mm": 0.25, "fill": 0.8},
    {"name": "ambient_light", "fraction": 0.5},
]
NOISE = {
    "gaussian-25dB": [{"name": "gaussian_noise", "snr_db": 25}],
    "shot-2e5": [{"name": "shot_noise", "photons": 2e5}],
}
ADC = [{"name": "quantize", "bits": 12}]
CALIBRATION_DISTANCES_MM = (200.0, 250.0, 300.0)


def effects(noise: str) -> list[dict[str, Any]]:
    return [*OPTICS, *NOISE[noise], *ADC]


def cameras() -> dict[str, CameraModel]:
    base = PRESETS["paper-sim"]
    aware = dataclasses.replace(base, mask="binary", wavelength_band_nm=BAND_NM, name="paper-sim/aware")
    return {"geometric": base, "aware": aware}


def calibration_frames(noise: str, seed: int) -> list[np.ndarray]:
    frames = []
    for i, z in enumerate(CALIBRATION_DISTANCES_MM):
        scene = qr_scene(f"CAL-{i}", z, 3, "H", 200.0, "paper-sim", effects(noise), seed + 7919 * (i + 1))
        frames.append(render(scene)[0])
    return frames


def run(quick: bool, seed: int) -> dict[str, Any]:
    distances = list(range(150, 351, 25 if quick else 10))
    results: dict[str, Any] = {"distances_mm": distances, "conditions": {}}
    for noise in NOISE:
        cams = cameras()
        t = time.perf_counter()
        cal = calibrate(calibration_frames(noise, seed), CALIBRATION_DISTANCES_MM, cams["aware"])
        cal_s = time.perf_counter() - t
        cams["calibrated"] = cal.camera
        rows = []
        for version in range(1, 7):
            for k, z in enumerate(distances):
                ecc = "LMQH"[(version + k) % 4]
                frame_seed = seed * 100_000 + version * 1000 + z
                payload = f"R{version}{ecc}{z}-{frame_seed % 97:02d}"
                frame, _ = render(
                    qr_scene(payload, float(z), version, ecc, 200.0, "paper-sim", effects(noise), frame_seed)
                )
                for name, cam in cams.items():
                    result = scan(frame, cam, ScanOptions(decode_backprop=True, keep_images=False))
                    rows.append(
                        {
                            "camera": name,
                            "version": version,
                            "ecc": ecc,
                            "distance_mm": z,
                            "found_mm": result.distance_mm,
                            "admm_ok": payload in [c.text for c in result.codes],
                            "bp_ok": payload in [c.text for c in result.backprop_codes or []],
                            "scan_ms": result.timings_ms["total"]
                            - result.timings_ms.get("decode_backprop", 0.0),
                            "snr_db": result.quality["noise"]["snr_db"],
                        }
                    )
        summary = {}
        for name in cams:
            mine = [r for r in rows if r["camera"] == name]
            err = [abs(r["found_mm"] - r["distance_mm"]) / r["distance_mm"] for r in mine]
            summary[name] = {
                "frames": len(mine),
                "admm_pct": percent([r["admm_ok"] for r in mine]),
                "bp_pct": percent([r["bp_ok"] for r in mine]),
                "distance_error_pct": {"mean": percent(err), "max": 100 * max(err)},
                "scan_ms_median": statistics.median(r["scan_ms"] for r in mine),
            }
        results["conditions"][noise] = {
            "calibration": {**cal.to_dict(), "seconds": cal_s},
            "summary": summary,
            "rows": rows,
        }
    return results


def report_lines(results: dict[str, Any]) -> list[str]:
    """The markdown tables of a run (also a section of ``fzascan bench``'s report)."""
    lines: list[str] = []
    for noise, cond in results["conditions"].items():
        cal = cond["calibration"]
        lines += [
            "",
            f"### {noise}: calibrated d = {cal['mask_distance_mm']:.3f} mm (true 2.550, model 2.500)",
            "",
            "| camera | ADMM % | BP % | distance error mean / max % | scan ms |",
            "|---|---|---|---|---|",
        ]
        for name, s in cond["summary"].items():
            e = s["distance_error_pct"]
            lines.append(
                f"| {name} | {s['admm_pct']:.1f} | {s['bp_pct']:.1f} | {e['mean']:.2f} / {e['max']:.2f} "
                f"| {s['scan_ms_median']:.0f} |"
            )
    return lines


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path("bench-out/realistic"))
    parser.add_argument("--seed", type=int, default=3)
    args = parser.parse_args(argv)
    t = time.perf_counter()
    results = run(args.quick, args.seed)
    results.update(machine=machine(), seed=args.seed, quick=args.quick, seconds=time.perf_counter() - t)
    print("\n".join(report_lines(results)))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "results.json").write_text(json.dumps(results, indent=1))
    print(f"\nwrote {args.out / 'results.json'} ({results['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
